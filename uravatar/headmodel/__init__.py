"""The head model every stage shares: the template grid's topology (``topology``) and the
parametric rig (``rig``). The synthetic world builds on it; it imports nothing of the world."""
