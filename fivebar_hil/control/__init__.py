"""The controller host: estimator, design tables, controller registry and the checks of each command."""
