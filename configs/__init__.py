"""glob3r_ns.configs"""
