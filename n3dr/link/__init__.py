"""n3dr.link"""
