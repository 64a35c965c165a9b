"""Analytic moment matching."""
