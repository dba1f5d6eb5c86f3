"""Network building blocks shared by the learned components (torch)."""
