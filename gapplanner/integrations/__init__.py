"""Adapters that put the gap planner into other stacks.

Each adapter imports its stack only when it is imported itself, so ``import gapplanner`` never
needs them: ``gapplanner.integrations.commonroad`` (``pip install aql-map[commonroad]``) and
``gapplanner.integrations.highway_env`` (``pip install aql-map[highway-env]``).
"""
