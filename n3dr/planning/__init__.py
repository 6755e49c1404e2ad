"""n3dr.planning"""
