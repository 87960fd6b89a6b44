"""Scan → initial fbm field (MODEL_SPEC §12, P §2.5) and the seeded synthetic microradiograph (SCAN_RECIPE).

Public API:

* :func:`generate_scan` / :func:`generate`: synthetic microradiographs (presets 'young', 'elderly').
* :func:`prepare`: scan file or array → (Section, Stages); :func:`load_section`: scan or fbm grid → Section.
* :func:`bundled_scan_path`, :func:`bundled_section`: the shipped example scans.
"""
from taichi_bone.scan.frame import Orientation
from taichi_bone.scan.generator import SyntheticScan, generate, generate_scan
from taichi_bone.scan.loader import load_fbm_grid, load_image, save_section
from taichi_bone.scan.pipeline import Stages, bundled_scan_path, bundled_section, load_section, prepare
from taichi_bone.scan.presets import GENERATOR_VERSION, PRESETS, ScanParams, scan_preset

__all__ = [
           "GENERATOR_VERSION",
           "PRESETS",
           "Orientation",
           "ScanParams",
           "Stages",
           "SyntheticScan",
           "bundled_scan_path",
           "bundled_section",
           "generate",
           "generate_scan",
           "load_fbm_grid",
           "load_image",
           "load_section",
           "prepare",
           "save_section",
           "scan_preset",
]
