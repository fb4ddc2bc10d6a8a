"""Physics: what a body is and how it falls, independent of any scene or file.

Bodies and their fluid (paper Sect. 4.1), the Re-I* phase diagram (Fig. 3), the six primitive
motions and their Markov chains (Sect. 4.3), orientation analysis, the trajectory database
(Sect. 4.2) and the intermittent flutter/tumble regimes (docs/design.md §19).
"""
