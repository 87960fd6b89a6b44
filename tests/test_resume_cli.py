"""Result folders as a user meets them: overwrite refusal, the one-writer lock, resume checks, write faults."""
import pytest

from taichi_bone import outdir
from taichi_bone.errors import BadInput


def test_claim_refuses_to_replace_a_result_silently(tmp_path):
    out = tmp_path / "r"
    with outdir.claim(out, marker="result.nc") as c:
        assert not c.resuming and not c.replaced
        (out / "result.nc").write_text("old")
        (out / "summary.json").write_text("{}")
    with pytest.raises(BadInput, match="--resume.*--overwrite.*another --out"):
        with outdir.claim(out, marker="result.nc"):
            pass
    assert (out / "result.nc").read_text() == "old"
    with outdir.claim(out, marker="result.nc", overwrite=True, clear=["summary.json"]) as c:
        assert c.replaced and not (out / "result.nc").exists() and not (out / "summary.json").exists()
    with pytest.raises(BadInput, match="holds no run result"):
        with outdir.claim(out, marker="result.nc", resume=True):
            pass
    with pytest.raises(BadInput, match="not both"):
        with outdir.claim(out, marker="result.nc", resume=True, overwrite=True):
            pass


def test_claim_holds_a_lock_until_released(tmp_path):
    with outdir.claim(tmp_path, marker="result.nc"):
        with pytest.raises(BadInput, match="another taichi-bone process"):
            with outdir.claim(tmp_path, marker="result.nc"):
                pass
    with outdir.claim(tmp_path, marker="result.nc"):   # released at the end of the block
        pass


def test_check_same_names_what_differs(tmp_path):
    stored = {"params": {"hormones": {"PTH_osteoporosis_pM": 2.954}}, "version": "0.1.0"}
    outdir.check_same(stored, dict(stored), out_dir=tmp_path)
    with pytest.raises(BadInput, match=r"hormones\.PTH_osteoporosis_pM: 2.954 in the result, 3.1 now"):
        outdir.check_same(stored, {**stored, "params": {"hormones": {"PTH_osteoporosis_pM": 3.1}}}, out_dir=tmp_path)
    with pytest.raises(BadInput, match="without a fingerprint"):
        outdir.check_same(None, stored, out_dir=tmp_path)
