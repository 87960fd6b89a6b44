"""Studies of many runs: grids, global sensitivity analyses (SALib) and cohorts, on Dask distributed.

* :func:`load_study` reads and checks a study file (:mod:`.spec`); :mod:`.design` builds what varies;
* :func:`run_study` runs it in chunks of K ensemble members per Dask task (:mod:`.execute`) into a result
  folder that survives interruption (:mod:`.store`);
* :mod:`.outputs` is the registry of per-run outputs; :mod:`.analyze` gives Sobol'/Morris indices and figures.

docs/studies.md describes the study file, the command ``taichi-bone study FILE.toml --out DIR`` and Dask use.
"""
from .design import Design, Factor, parse_design
from .outputs import OUTPUTS, cortical_depth, site_analysis
from .runner import run_study
from .spec import Study, load_study, study_file

__all__ = ["OUTPUTS", "Design", "Factor", "Study", "cortical_depth", "load_study", "parse_design", "run_study",
           "site_analysis", "study_file"]
