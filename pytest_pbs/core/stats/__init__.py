"""Statistics of METHOD section 3, on cells.

LLR, selection, regions, Moran's I, Wilson intervals, localisation metrics.
"""
