"""Analysis: written files read back (validation, tracks), the statistics a supervisor reads,
plots, previews and the live view.
"""
