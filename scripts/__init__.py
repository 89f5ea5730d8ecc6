"""glob3r_ns.scripts"""
