"""rlselect: the learning half of AQL-MAP.

``dataset`` (chunked, checksummed transition datasets), ``collect`` (parallel SUMO collection),
``network`` (DeepSets Q-networks, Table I), ``trainer`` (fixed-batch double-Q training,
Algorithm 1), ``agent`` (argmax-q gap selection, Algorithm 2); ``python -m rlselect`` runs them.
Importing the package imports nothing heavy (no torch, no SUMO). See ``docs/learner.md``.
"""
