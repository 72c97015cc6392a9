"""Metrics of the paper and the ``ovow bench`` runner."""
