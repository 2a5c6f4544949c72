"""Shape signals: curvature and blebs of cell surfaces, as per-vertex signals (paper Fig. 4B)."""
