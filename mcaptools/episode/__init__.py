"""The MCAP episode format: writer, reader and in-place channel replacement (rewrite)."""
