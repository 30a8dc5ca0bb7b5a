"""Reports: JSON (schemas/report.schema.json), HTML, manifest and the terminal summary."""
