"""Policies: how Π_θ is parameterised."""
