"""Experiments: run directories, the jobs behind the CLI, tables and reports."""
