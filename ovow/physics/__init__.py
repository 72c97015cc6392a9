"""Stage 4 of the paper: ground plane, contact projection, support; MuJoCo verification."""
