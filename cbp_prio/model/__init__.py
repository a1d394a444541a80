"""The CBP network, its losses and its training loop (torch; the only subpackage that imports torch)."""
