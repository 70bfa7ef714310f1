"""Raw data format (docs/data-format.md): safe names, atomic writes, readers and writers."""
