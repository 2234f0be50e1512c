"""Type stubs of the compiled kernels (rust/src/bindings).

Arrays are float32 unless stated; stacks are (F, H, W, 3) C-contiguous.
"""

__version__: str

# --- separation ---

# --- illuminant ---

# --- normals ---

# --- ambiguity ---

# --- integrate ---

# --- mesh ---

# --- indoor ---
