"""Settings files: YAML as strict as JSON and TOML (same settings, same errors naming the
file, the key path and the line)."""

from __future__ import annotations

import builtins
import json
import subprocess
import sys

import pytest
from msapr.config.run import resolve
from msapr.config.structured import ConfigError, load_file, to_dict

SETTINGS = {"train": {"lr": 1e-4, "steps": 20, "amp": "none", "channels_last": False,
                      "train_only": ["position.head"]},
            "loss": {"s_x": -3.0, "s_q": -6.5},
            "data": {"mixing": "weights", "weights": {"indoor": 2.0}}}
YAML = """\
# the same settings as SETTINGS
train:
  lr: 1e-4          # a number in YAML 1.2 and JSON (PyYAML alone would read text)
  steps: 20
  amp: none
  channels_last: false
  train_only: [position.head]
loss: {s_x: -3.0, s_q: -6.5}
data:
  mixing: weights
  weights:
    indoor: 2
"""
TOML = """\
[train]
lr = 1e-4
steps = 20
amp = "none"
channels_last = false
train_only = ["position.head"]
[loss]
s_x = -3.0
s_q = -6.5
[data]
mixing = "weights"
weights = { indoor = 2.0 }
"""


def test_yaml_json_and_toml_files_give_the_same_settings(tmp_path):
    files = {"a.yaml": YAML, "b.json": json.dumps(SETTINGS), "c.toml": TOML, "d.yml": YAML}
    resolved = []
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        data = load_file(tmp_path / name)
        resolved.append(to_dict(resolve("tiny", [data])))
    assert all(r == resolved[0] for r in resolved)
    assert resolved[0]["train"]["lr"] == 1e-4 and resolved[0]["data"]["weights"] == {
        "indoor": 2.0}


@pytest.mark.parametrize("text, message", [
    ("train:\n  lr: 1e-4\n  lr: 2\n", r"\.yaml line 3: setting train\.lr is given twice"),
    ("train:\n  lrr: 1e-4\n", r"config file .*\.yaml: unknown setting train\.lrr; known"),
    ("train:\n  channels_last: yes\n", r"train\.channels_last: expected true or false, got 'yes'"),
    ("train:\n  lr: [1\n", r"\.yaml line 3 column 1: expected ',' or ']'"),
    ("- 1\n- 2\n", r"expected a table of settings at the top"),
    ("train:\n  seed: !!python/object:os.system x\n", r"\.yaml line 2 column 9"),
])
def test_bad_yaml_is_an_error_naming_file_key_and_line(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        resolve("tiny", [load_file(path)], sources=[str(path)])


def test_a_yaml_file_without_a_yaml_suffix_says_so(tmp_path):
    path = tmp_path / "settings.json"
    path.write_text(YAML)
    with pytest.raises(ConfigError, match=r"does not parse: .*YAML files need the \.yaml"):
        load_file(path)


def test_yaml_without_pyyaml_says_what_to_install(tmp_path, monkeypatch):
    real = builtins.__import__

    def no_yaml(name, *a, **k):
        if name == "yaml":
            raise ImportError("no yaml")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_yaml)
    (tmp_path / "x.yaml").write_text(YAML)
    with pytest.raises(ConfigError, match=r'pip install "msapr\[yaml\]"'):
        load_file(tmp_path / "x.yaml")


def test_msapr_config_prints_yaml_that_reads_back(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "msapr", "config", "--preset",
                           "reference-cambridge", "--format", "yaml"], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    (tmp_path / "rc.yaml").write_text(proc.stdout)
    assert to_dict(resolve("tiny", [load_file(tmp_path / "rc.yaml")])) == to_dict(
        resolve("reference-cambridge"))
