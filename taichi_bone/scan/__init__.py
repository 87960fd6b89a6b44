"""Scan → initial fbm field (docs/model.md §12, P §2.5) and the seeded synthetic microradiograph (docs/scans.md).

Public API:

* :func:`generate_scan` / :func:`generate`: synthetic microradiographs (presets 'young', 'elderly').
* :func:`prepare`: scan file or array → (Section, Stages); :func:`load_section`: scan or fbm grid → Section.
* :func:`bundled_scan_path`, :func:`bundled_section`: the shipped example scans.
* :func:`read_scan`: one slice of a DICOM file or series, a TIFF stack or an image; :class:`References`:
  the density path's marrow and bone references (docs/scans.md §7).
* :func:`generate_ct`, :func:`write_dicom`, :func:`write_tiff_stack`: synthetic clinical CT and µCT stacks
  (docs/scans.md §11); :func:`cached_prepare`: a prepared section from the on-disk cache.
"""
from taichi_bone.scan.cache import cached_prepare
from taichi_bone.scan.ct import CTParams, generate_ct, write_dicom, write_tiff_stack
from taichi_bone.scan.density import References
from taichi_bone.scan.frame import Orientation
from taichi_bone.scan.generator import SyntheticScan, generate, generate_scan
from taichi_bone.scan.loader import load_fbm_grid, load_image, save_section
from taichi_bone.scan.pipeline import Stages, bundled_scan_path, bundled_section, load_section, prepare
from taichi_bone.scan.presets import GENERATOR_VERSION, PRESETS, ScanParams, scan_preset
from taichi_bone.scan.readers import read_scan

__all__ = [
           "CTParams",
           "GENERATOR_VERSION",
           "PRESETS",
           "Orientation",
           "References",
           "ScanParams",
           "Stages",
           "SyntheticScan",
           "bundled_scan_path",
           "bundled_section",
           "cached_prepare",
           "generate",
           "generate_ct",
           "generate_scan",
           "load_fbm_grid",
           "load_image",
           "load_section",
           "prepare",
           "read_scan",
           "save_section",
           "scan_preset",
           "write_dicom",
           "write_tiff_stack",
]
