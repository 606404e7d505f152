"""Writing files so that nothing a user wrote is lost: atomic writes (a complete file or
the old one, never a partial one), errors that name the path, and the checkpoints of
long runs. The lowest layer: it knows nothing of fields or flows."""
