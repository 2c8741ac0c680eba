"""Analysis beyond the tables (notebooks 03 and 06–08, ``python -m hfrl compare``): diagnostics, planner,
wide tests, ensembles and statistics. Imports the layers below it, never the other way round.
"""
