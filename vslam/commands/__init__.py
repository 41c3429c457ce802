"""CLI commands kept in their own modules; `vslam.cli` registers every one that is present."""
