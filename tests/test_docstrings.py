"""Every module, public class and public function of the package has a docstring (PhiFlow's habit).

The CLI's ``cmd_*`` handlers are exempt: their argparse help texts are their documentation.
"""
import importlib
import inspect
import pkgutil

import taichi_bone

MODULES = sorted({f"taichi_bone.{m.name}" for m in pkgutil.walk_packages(taichi_bone.__path__)}
                 | {"taichi_bone.kernels", "taichi_bone.assets"}
                 | {"taichi_bone.kernels.cells", "taichi_bone.kernels.mechanics", "taichi_bone.kernels.stimulus"})


def test_every_public_object_is_documented():
    missing = []
    for name in MODULES:
        mod = importlib.import_module(name)
        if not (mod.__doc__ or "").strip():
            missing.append(name)
        for attr, obj in vars(mod).items():
            if attr.startswith("_") or attr.startswith("cmd_"):
                continue
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == name \
                    and not (obj.__doc__ or "").strip():
                missing.append(f"{name}.{attr}")
    assert not missing, "undocumented: " + ", ".join(missing)


def test_each_model_module_names_its_paper_or_docs_section():
    for name in ("cells", "turnover", "micromechanics", "beam", "stimulus", "simulation", "calibration",
                 "studies", "scenarios"):
        doc = importlib.import_module(f"taichi_bone.{name}").__doc__
        assert "§" in doc or "Appendix" in doc or "eq." in doc, name
