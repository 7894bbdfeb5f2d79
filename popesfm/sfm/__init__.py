"""Incremental object-centric structure-from-motion: the stages of :func:`popesfm.sfm.pipeline.reconstruct`,
one module each."""
