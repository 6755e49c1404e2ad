"""n3dr.sim"""
