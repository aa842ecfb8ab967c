"""The camera uncertainty component (paper Sec. 3.3.2): how far off is the current pose estimate?

``icp``: coloured ICP of the observed frame against the scene model rendered at
the estimate, U_cu from its correction, and the stop rules; ``analysis``: does
the stop rule tell the truth (the paper's Figure 4)? It draws and caches the
samples; ``analysis_stats`` scores the rules on them and draws the figure.
"""
