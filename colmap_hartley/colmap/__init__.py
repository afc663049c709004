"""colmap"""
