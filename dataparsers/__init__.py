"""glob3r_ns.dataparsers"""
