"""Patient-specific shape models from MRI contours.

- :mod:`ralpmr.shape.icosphere` – icosahedral geodesic domes (reconstruction grids, RBF centres)
- :mod:`ralpmr.shape.esq` – extended superquadrics with spline-valued size and exponents (eq. 2)
- :mod:`ralpmr.shape.rbf` – the compactly supported Gaussian RBF residual on the sphere (eq. 3)
- :mod:`ralpmr.shape.hybrid` – fitting and reconstructing the hybrid ESQ + RBF model (eqs. 1, 4)
- :mod:`ralpmr.shape.poisson` – Poisson meshing of tubular / branching structures from contours
- :mod:`ralpmr.shape.metrics` – point-to-mesh and surface-to-surface distances
- :mod:`ralpmr.shape.preop` – the ``ralpmr preop`` pipeline (:func:`run_preop`;
  :func:`ralpmr.pipeline.records.load_preop` reads its output)
"""
