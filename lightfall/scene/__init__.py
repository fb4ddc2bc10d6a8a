"""The scene: its schema (TOML -> validated, hashable data), resolving it against its assets,
launches and jets, the pile's settings, the bodies' prototypes and the population drawn from it.
"""
