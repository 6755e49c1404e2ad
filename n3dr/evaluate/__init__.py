"""n3dr.evaluate"""
