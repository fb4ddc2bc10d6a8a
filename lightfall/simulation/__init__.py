"""The simulation: the scene's bodies -> Model / State (types), and the step that advances
every body in parallel (the Simulator, launching lightfall.kernels).
"""
