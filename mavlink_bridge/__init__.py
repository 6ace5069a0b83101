"""Everything that touches pymavlink lives in this package (imported lazily)."""
