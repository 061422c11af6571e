"""The training configuration: the written defaults read back to the defaults, and the layers' precedence."""

from __future__ import annotations

import pytest
import yaml

from xray6d.errors import ConfigError
from xray6d.model.config import DEFAULT_AUG, HYP, TrainConfig, build_config, defaults_yaml


def test_the_written_defaults_read_back_as_the_defaults(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(defaults_yaml())
    assert build_config(f) == TrainConfig()
    raw = yaml.safe_load(defaults_yaml())
    assert set(raw) == set(TrainConfig.model_fields)
    assert {k: v for k, v in raw["hyp"].items() if k != "aug"} == HYP and raw["hyp"]["aug"] == DEFAULT_AUG


def test_flags_win_over_hyp_which_wins_over_the_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("epochs: 7\nimg: 320\nhyp: {lr0: 0.002, kp: 3.0, aug: {degrees: 10}}\n")
    h = tmp_path / "h.yaml"
    h.write_text("lr0: 0.004\naug: {scale: 0.1}\n")
    c = build_config(f, h, epochs=9, img=None, data="d.yaml")
    assert (c.epochs, c.img, c.data) == (9, 320, "d.yaml")  # a flag left out (None) keeps the file's value
    assert (c.hyp.lr0, c.hyp.kp) == (0.004, 3.0)
    assert (c.hyp.aug.degrees, c.hyp.aug.scale, c.hyp.aug.shear) == (10, 0.1, DEFAULT_AUG["shear"])


@pytest.mark.parametrize("text, field, words", [
    ("hyp: {aug: {blur: 1}}\n", "hyp.aug.blur", "allowed: background, gain"),
    ("imgsz: 640\n", "imgsz", "allowed: data, cfg"),
    ("img: 100\n", "img", "multiple of 32"),
    ("cfg: q\n", "cfg", "'n', 's'"),
    ("hyp: {lr0: .nan}\n", "hyp.lr0", ""),
    ("hyp: {aug: {background: 1.5}}\n", "hyp.aug.background", "less than or equal to 1"),
    ("precision: fp16\n", "precision", "'auto', 'fp32' or 'bf16'"),
])
def test_a_bad_file_names_the_file_and_the_key(tmp_path, text, field, words):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        build_config(f)
    assert e.value.path == str(f) and e.value.field == field and words in e.value.detail


def test_a_bad_flag_names_the_option():
    with pytest.raises(ConfigError) as e:
        build_config(None, None, crop=33)
    assert e.value.path is None and e.value.field == "--crop" and "multiple of 32" in e.value.detail
