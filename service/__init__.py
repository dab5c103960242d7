"""ocptune service layer: CLI (and later the HTTP API)."""
