"""Plots a researcher would rather look at than read (matplotlib, Agg backend)."""
