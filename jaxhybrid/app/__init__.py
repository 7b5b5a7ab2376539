"""What users run: the config schema and its validation, the CLI and its commands (reproduce,
sweep, tune, bench, export-mjcf, config), progress, tables, reports and figures. The only
layer that prints or chooses where files go."""
