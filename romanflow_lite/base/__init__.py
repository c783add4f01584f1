"""The ground floor: file I/O (atomic writes, checkpoints) and the results schema with its
statistics. Everything above may import it; it imports nothing of the package."""
