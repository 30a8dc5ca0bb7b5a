"""Reports: JSON (METHOD section 6 schema) and the terminal summary."""
