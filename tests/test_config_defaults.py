"""Each config default lives in one place: the schema (nmdp_torch/config/*.py). A yaml under
conf/<group>/ sets only what differs from its schema, so changing a default means changing
one line."""

from __future__ import annotations

import glob
import os

from omegaconf import OmegaConf

from conftest import ROOT
from nmdp_torch.config import GROUPS


def _schema_reference(defaults):
    for d in defaults or []:
        if isinstance(d, dict):
            for k, v in d.items():
                if k.startswith("/schema/"):
                    group, _, package = k[len("/schema/"):].partition("@")
                    return group, v, package
    return None


def repeated_defaults(conf_dir: str) -> list[str]:
    """``file: key`` for every key of an option yaml equal to its schema's default."""
    found = []
    for path in sorted(glob.glob(os.path.join(conf_dir, "*", "*.yaml"))):
        raw = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
        ref = _schema_reference(raw.pop("defaults", None))
        if ref is None:
            continue
        group, name, package = ref
        schema = OmegaConf.to_container(OmegaConf.structured(GROUPS[group].SCHEMAS[name]), resolve=False)
        body = raw if package == "_here_" else raw.get(package, {})
        found += [f"{os.path.relpath(path, conf_dir)}: {k}" for k, v in body.items()
                  if k in schema and schema[k] == v]
    return found


def test_no_yaml_repeats_a_schema_default():
    assert repeated_defaults(os.path.join(ROOT, "conf")) == []


def test_the_check_finds_a_repeated_default(tmp_path):
    (tmp_path / "critic").mkdir()
    (tmp_path / "critic" / "lstd.yaml").write_text(
        "defaults:\n  - /schema/critic@_here_: lstd\n  - _self_\n\nlam: 0.5\nridge: 0.1\n")
    (tmp_path / "problem").mkdir()
    (tmp_path / "problem" / "lds_file.yaml").write_text(
        "# @package _global_\ndefaults:\n  - /schema/problem@problem: lds_file\n  - _self_\n\nproblem:\n  path: ???\n")
    assert repeated_defaults(str(tmp_path)) == ["critic/lstd.yaml: lam", "problem/lds_file.yaml: path"]
