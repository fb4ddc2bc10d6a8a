"""The output: frame sinks (docs/design.md §9, §16) — the streamed UsdGeom.PointInstancer
(one file, value clips, farm chunks), detach layers, flattening — and the run pipeline
scene -> simulator -> sinks.
"""
