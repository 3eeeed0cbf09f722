import json

import pytest
from msapr.config.run import PRESETS, RunConfig, preset, resolve, run_config_from_dict
from msapr.config.structured import ConfigError, load_file, parse_overrides, to_dict


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_round_trips_through_plain_data(name):
    cfg = preset(name)
    data = json.loads(json.dumps(to_dict(cfg)))
    assert run_config_from_dict(data) == cfg


def test_paper_preset_has_the_papers_values():
    cfg = preset("paper")
    m = cfg.model
    assert (m.backbone, m.d_model, m.nhead, m.dim_feedforward) == ("efficientnet-b0", 256, 4, 256)
    assert (m.enc_layers_position, m.dec_layers_position) == (6, 6)
    assert (m.enc_layers_orientation, m.dec_layers_orientation) == (6, 6)
    assert (m.position_endpoint, m.orientation_endpoint) == (4, 3)
    assert (cfg.train.batch_size, cfg.train.lr, cfg.train.eps) == (8, 1e-4, 1e-10)
    assert cfg.augment.crop == 224


def test_overrides_apply_in_order_and_are_typed(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"train": {"lr": 0.5, "steps": 7}}))
    cfg = resolve("tiny", [load_file(f)], parse_overrides(["train.lr=3e-4", "model.nhead=2"]))
    assert cfg.train.lr == 3e-4 and cfg.train.steps == 7 and cfg.model.nhead == 2


def test_toml_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[train]\nsteps = 5\n")
    assert resolve("tiny", [load_file(f)]).train.steps == 5


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.lrr=1"], "unknown setting train.lrr"),
        (["train.steps=abc"], "train.steps: expected an integer"),
        (["model.backbone=resnet"], "model.backbone"),
        (["model.nhead=3"], "not divisible"),
        (["nokey"], "expected KEY=VALUE"),
        (["train.temperature_min=2"], r"train\.temperature_min.*must be in \[0\.05, 1\]"),
    ],
)
def test_bad_settings_name_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message):
        resolve("tiny", overrides=parse_overrides(overrides))


def test_bad_file_names_the_file(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(ConfigError, match=r"bad\.json"):
        load_file(f)
    with pytest.raises(ConfigError, match="does not exist"):
        load_file(tmp_path / "missing.toml")


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("huge")


def test_default_is_paper():
    """The defaults are the paper's values; `paper` is its 7Scenes recipe built on them."""
    paper = preset("paper")
    assert resolve() == paper == preset("paper-7scenes")
    defaults = RunConfig()
    assert paper.model == defaults.model
    for key in ("lr", "beta1", "beta2", "eps", "batch_size"):
        assert getattr(paper.train, key) == getattr(defaults.train, key)
    assert (paper.augment.crop, paper.augment.resize_short) == (224, 256)


def test_credentials_are_redacted_at_any_depth_and_nothing_else():
    from msapr.config.redact import REDACTED, redact, redacted_keys

    options = {"endpoint_url": "http://h", "anon": False, "key": "AKIA", "token": None,
               "client_kwargs": {"region_name": "eu", "aws_secret_access_key": "s",
                                 "aws_access_key_id": "id", "headers": {"X-Trace": "t"}},
               "config_kwargs": {"signature_version": "s3v4"}, "sse_kms_key_id": "k1",
               "account_key": "a", "sas_token": "t", "password": "p",
               "gcs": {"token": {"private_key": "pk", "client_email": "e"}}}
    out = redact(options)
    assert out == {"endpoint_url": "http://h", "anon": False, "key": REDACTED, "token": None,
                   "client_kwargs": {"region_name": "eu", "aws_secret_access_key": REDACTED,
                                     "aws_access_key_id": REDACTED,
                                     "headers": {"X-Trace": REDACTED}},
                   "config_kwargs": {"signature_version": "s3v4"}, "sse_kms_key_id": "k1",
                   "account_key": REDACTED, "sas_token": REDACTED, "password": REDACTED,
                   "gcs": {"token": {"private_key": REDACTED, "client_email": REDACTED}}}
    assert options["key"] == "AKIA"  # a copy: the run keeps the real values
    assert len(redacted_keys(out)) == 9
    for name in PRESETS:  # no setting of a recipe looks like a credential
        assert redact(to_dict(preset(name))) == to_dict(preset(name))
