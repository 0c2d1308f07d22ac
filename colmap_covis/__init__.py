"""colmap_covis"""
