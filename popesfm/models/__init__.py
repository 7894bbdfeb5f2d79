"""Model backends behind small interfaces (segmenters, matchers, global descriptors).

Nothing here loads a model at import time; every backend loads lazily, once, through
:mod:`popesfm.models.weights`.
"""
