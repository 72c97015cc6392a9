"""Stages 1-3 of the paper: video -> Scene, one module per stage, backends behind Protocols."""
