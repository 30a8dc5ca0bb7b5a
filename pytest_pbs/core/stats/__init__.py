"""Statistics of docs/method.md §3, on cells.

LLR, selection, regions, Moran's I, Wilson intervals, localisation metrics.
"""
