"""Pair datasets for training and evaluation (synthetic, ZInD tours, Zillow pair files)."""
