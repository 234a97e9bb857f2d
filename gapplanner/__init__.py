"""AQL-MAP."""
