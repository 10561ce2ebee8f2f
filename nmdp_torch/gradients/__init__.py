"""Policy-gradient estimators, each theorem in one named function (see MATH.md)."""
