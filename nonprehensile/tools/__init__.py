"""What the user runs besides training: eval, play (Rerun, USD, video), export, deploy-sim and bench, and the
checks of their inputs before any work."""
