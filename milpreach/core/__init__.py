"""The bottom layer: networks, NNDMs, sets, the horizon graph, errors and input validation.

Nothing here imports another milpreach subpackage.
"""
