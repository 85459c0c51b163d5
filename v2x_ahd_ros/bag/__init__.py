"""Bag I/O: layout, streaming reader, writer, detection conversions."""
