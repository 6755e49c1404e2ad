"""n3dr.nearrt"""
