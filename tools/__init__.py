"""Command line (``hybrid-felan``) and scripts."""
