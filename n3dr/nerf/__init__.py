"""n3dr.nerf"""
