"""The typed configuration: every conf/ group file equals its dataclass defaults, the generic loader
rejects what cannot work (naming the key), and the resume key is exactly the semantic fields."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import pytest
import yaml

from jaxeval.config import field, load, semantic_dict, to_dict
from jaxeval.errors import ConfigError
from jaxeval.plugin import PLUGINS, plugin_class
from jaxeval.settings import RunConfig, load_settings

CONF = Path(__file__).resolve().parents[1] / "conf"


def _yaml(path: Path) -> dict:
    d = yaml.safe_load(path.read_text()) or {}
    return {k: v for k, v in d.items() if k not in ("defaults", "name")}


@pytest.mark.parametrize("name", sorted(PLUGINS))
def test_every_group_default_file_equals_its_dataclass(name):
    cls = plugin_class(name).Config
    path = CONF / name / "default.yaml"
    assert path.is_file(), f"plugin {name} has no conf/{name}/default.yaml"
    d = _yaml(path)
    assert load(cls, d, name) == cls(), f"conf/{name}/default.yaml differs from {cls.__name__}'s defaults"
    # and the file lists every key (so the yaml documents the whole group)
    assert set(to_dict(cls())) - {f.name for f in dataclasses.fields(cls) if f.metadata.get("internal")} == set(d), name
    off = CONF / name / "off.yaml"
    if off.is_file():
        assert getattr(load(cls, _yaml(off), name), "enabled", False) is False


def test_occlusion_group_defaults_build_the_kernel_defaults():
    """A library caller's ``D4Config()`` (``occlusion.evaluate_objects``' default) is the D4 the CLI runs
    with conf/occlusion/default.yaml: one set of defaults, not two."""
    from jaxeval.metrics.occlusion import D4Config, OcclusionConfig

    built, _ = OcclusionConfig().build()
    assert built == D4Config(), (built, D4Config())
    # and with the D1 alignment the CLI hands it (conf/align/exhaustive.yaml: engine named, the same procedure)
    from jaxeval.geometry.align import AlignConfig

    cli_align = load(AlignConfig, yaml.safe_load((CONF / "align" / "exhaustive.yaml").read_text()), "align")
    built, _ = OcclusionConfig().build(cli_align)
    lib = D4Config()
    assert built == dataclasses.replace(lib, masked=dataclasses.replace(
        lib.masked, align=dataclasses.replace(lib.masked.align, engine="exhaustive"))), (built, lib)


def test_top_level_defaults_equal_run_config():
    d = yaml.safe_load((CONF / "config.yaml").read_text())
    top = {k: v for k, v in d.items() if k in RunConfig.__dataclass_fields__}
    assert load(RunConfig, top) == RunConfig()
    assert set(top) == set(RunConfig.__dataclass_fields__)


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: int = field(1, ge=0)
    b: float = field(0.5, semantic=False)


@dataclasses.dataclass(frozen=True)
class _Outer:
    enabled: bool = field(True)
    mode: str = field("x", choices=("x", "y"))
    levels: tuple[float, ...] = field((1.0,), gt=0)
    inner: _Inner = field(default_factory=_Inner)
    flat: _Inner = field(default_factory=_Inner, flatten=True)
    maybe: Optional[int] = field(None)
    threads: int = field(2, semantic=False)


def test_loader_checks_types_bounds_choices_and_keys():
    assert load(_Outer, {}) == _Outer()
    got = load(_Outer, {"levels": 3, "inner": {"a": 4}, "a": 7, "maybe": 2, "mode": "y"}, "g")
    assert got.levels == (3.0,) and got.inner.a == 4 and got.flat.a == 7 and got.maybe == 2 and got.mode == "y"
    cases = [({"threadz": 1}, "unknown config key g.threadz; allowed in g:"),
             ({"enabled": "yes"}, "g.enabled='yes' must be true or false"),
             ({"mode": "z"}, "g.mode='z' must be one of ['x', 'y']"),
             ({"levels": [1, -2]}, "must be > 0"),
             ({"inner": {"a": -1}}, "g.inner.a=-1 must be >= 0"),
             ({"a": "many"}, "g.a='many' is not an integer"),
             ({"inner": {"c": 1}}, "unknown config key g.inner.c"),
             ({"maybe": 1.5}, "g.maybe=1.5 is not an integer"),
             ({"threads": True}, "is not an integer")]
    for bad, message in cases:
        with pytest.raises(ConfigError) as info:
            load(_Outer, bad, "g")
        assert message in str(info.value), (bad, str(info.value))


def test_semantic_dict_drops_non_semantic_fields_at_any_depth():
    sem = semantic_dict(_Outer())
    assert "threads" not in sem and "b" not in sem["inner"] and "b" not in sem["flat"] and sem["inner"]["a"] == 1


def _settings(over: list[str]):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return load_settings(OmegaConf.to_container(compose(config_name="config", overrides=over), resolve=True))


def test_resume_key_ignores_non_semantic_keys_only():
    base = _settings([]).hash()
    for over in (["collision.threads=7"], ["stability.chunk=64"], ["batch_size=4"], ["progress=false"],
                 ["figures.max_scenes=1"], ["chunk_size=3"], ["collision.processes=2"]):
        assert _settings(over).hash() == base, over
    for over in (["seed=1"], ["stability.thresholds_deg=[5]"], ["collision.pair_distance_mm=5"],
                 ["occlusion.keep=3"], ["n_points=1000"], ["placement=model"], ["accuracy.threshold_mm=4"]):
        assert _settings(over).hash() != base, over
