"""toapos.analysis.studies."""
