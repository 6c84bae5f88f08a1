"""The two-stage trainer (Stage 1 affine-invariant point maps; Stage 2 scale and ray-direction fields)."""
