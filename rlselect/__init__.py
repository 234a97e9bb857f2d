"""rlselect."""
