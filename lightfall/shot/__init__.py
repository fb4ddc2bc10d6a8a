"""The shot's assets: the user's files read with bounds (docs/design.md §17), terrain and
colliders, the wind (log law, fBm turbulence, volumes), USD sources of emitters and their axes.
"""
