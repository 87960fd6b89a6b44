import dataclasses

import pytest

from taichi_bone import params
from taichi_bone.errors import BadInput


def test_presets_differ_only_where_the_docs_say():
    p, c = params.preset("paper"), params.preset("consistent")
    assert p.bone.s_f == 100.0 and c.bone.s_f == 1.0
    assert p.hormones.PTH_osteoporosis_pM == 2.954
    assert p.cells == c.cells and p.micro == c.micro and p.loads == c.loads


def test_unknown_preset():
    with pytest.raises(BadInput, match="unknown preset"):
        params.preset("papr")


@pytest.mark.parametrize("section,key,value", [
    ("cells", "D_OCp_per_day", -1.0),
    ("bone", "s_f", 0.0),
    ("numerics", "dt_day", 50.0),
    ("stimulus", "kind", "strain"),
    ("cells", "A_OBa_per_day", float("nan")),
])
def test_range_checks(section, key, value):
    with pytest.raises(BadInput, match=key):
        params.preset().with_values(**{section: {key: value}})


def test_every_field_documents_unit_symbol_source():
    for cls in params.SECTION_CLASSES.values():
        for f in dataclasses.fields(cls):
            assert {"unit", "symbol", "source"} <= set(f.metadata), f"{cls.__name__}.{f.name}"


def test_round_trip_dict():
    p = params.preset("consistent").with_values(stimulus={"kind": "tissue"})
    assert params.ModelParams.from_dict(p.to_dict()) == p
