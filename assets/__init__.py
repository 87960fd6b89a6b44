"""Bundled example scans: seeded synthetic microradiographs (young, elderly) at 14 um with JSON sidecars.

Made by ``scripts/make_assets.py`` (the package's generator, docs/scans.md); a test regenerates them bit for bit.
"""
