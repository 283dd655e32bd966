"""Config validation: each bad value a careless user tries is refused with the key and the
expected range, all at once, before a run folder is touched; what a resume may change."""
import json

import pytest

from train.config import Config, ConfigError, apply_overrides, resume_changes


def _errors(*overrides):
    cfg = apply_overrides(Config(), list(overrides))
    with pytest.raises(ConfigError) as e:
        cfg.validate()
    return str(e.value)


@pytest.mark.parametrize("override, expected", [
    ("train.batch_size=-1", "'train.batch_size' must be an integer >= 1, got -1"),
    ("train.batch_size=0", "'train.batch_size' must be an integer >= 1, got 0"),
    ("train.ckpt_every=0", "'train.ckpt_every' must be an integer >= 1"),
    ("train.log_every=0", "'train.log_every' must be an integer >= 1"),
    ("train.max_steps=0", "'train.max_steps' must be an integer >= 1"),
    ("train.device=tpu", "'train.device' must be one of 'auto', 'cpu', 'cuda', got 'tpu'"),
    ("data.height=0", "'data.height' must be an integer >= 1, got 0"),
    ("objective.w_sdc=nan", "'objective.w_sdc' must be a finite number >= 0, got nan"),
    ("objective.w_nc=-0.5", "'objective.w_nc' must be a finite number >= 0, got -0.5"),
    ("train.lr=inf", "'train.lr' must be a finite number > 0, got inf"),
    ("train.betas=0.9,1.0", "'train.betas' must be two numbers in [0, 1)"),
    ("train.keep_checkpoints=0", "'train.keep_checkpoints' must be an integer >= 1"),
    ("train.on_nonfinite=ignore", "'train.on_nonfinite' must be one of 'stop', 'skip'"),
    ("objective.taus=0,1", "'objective.taus' must be distinct non-zero frame offsets"),
    ("eval.gt=sparse", "'eval.gt' must be one of 'dense', 'lidar'"),
    ("objective.prior_fit_stride=0", "'objective.prior_fit_stride' must be an integer >= 1, got 0"),
    ("objective.prior_affine=median", "'objective.prior_affine' must be one of 'fit', 'zero_shift'"),
])
def test_bad_value_is_named_with_its_range(override, expected):
    assert expected in _errors(override)


def test_all_problems_reported_at_once_and_defaults_pass():
    Config().validate()
    msg = _errors("train.batch_size=-1", "train.lr=inf", "model.min_depth=200")
    assert "train.batch_size" in msg and "train.lr" in msg and "'model.min_depth' < 'model.max_depth'" in msg


def test_all_weights_zero_is_refused():
    cfg = Config()
    for k in cfg.objective.term_weights():
        setattr(cfg.objective, "w_" + k, 0.0)
    with pytest.raises(ConfigError, match="every loss weight is 0"):
        cfg.validate()


def test_unparsable_override_names_the_key():
    with pytest.raises(ConfigError, match="'train.batch_size' expects an integer, got '1.5'"):
        apply_overrides(Config(), ["train.batch_size=1.5"])
    with pytest.raises(ConfigError, match="'objective.taus' expects comma-separated numbers"):
        apply_overrides(Config(), ["objective.taus=-1,x"])


def test_corrupt_config_file_is_named(tmp_path):
    p = tmp_path / "c.json"
    p.write_text("{oops")
    with pytest.raises(ConfigError, match=r"c\.json: corrupt JSON"):
        Config.load(str(p))
    Config().save(str(p))
    assert Config.load(str(p)).to_dict() == Config().to_dict()
    assert [q.name for q in tmp_path.iterdir()] == ["c.json"]   # no temporary left


def test_resume_changes_list_only_what_shaped_the_run():
    saved = json.loads(json.dumps(Config().to_dict()))
    cfg = apply_overrides(Config(), ["train.lr=0.5", "objective.w_sdc=0.01", "train.max_steps=99",
                                     "train.log_every=1", "eval.gt=lidar", "train.out=elsewhere"])
    assert resume_changes(saved, cfg) == ["objective.w_sdc: 0.001 -> 0.01", "train.lr: 0.0001 -> 0.5"]
