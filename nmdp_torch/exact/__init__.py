"""Ground truth: exact optimal solutions and exact evaluation of any policy."""
