"""Preset configurations, selectable by name: ``python -m train.train --preset paper_synthetic``.

Each ``<name>.json`` here holds a ``description``, optionally the ``dataset_factory`` of its data
(``module:function(cfg, split)``), and ``config``: the values it sets over :class:`train.config.Config`'s
defaults, section by section (the other values keep their defaults; ``--set`` still overrides).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

from train.config import Config

PRESET_DIR = Path(__file__).resolve().parent


def preset_names() -> List[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def read_preset(name: str) -> Dict[str, Any]:
    """The preset file ``name`` (a name listed by :func:`preset_names`) as a dict."""
    path = PRESET_DIR / f"{name}.json"
    if not path.is_file():
        raise KeyError(f"unknown preset {name!r} (presets in {PRESET_DIR}: {', '.join(preset_names())})")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    unknown = set(d) - {"description", "dataset_factory", "config"}
    if unknown or not isinstance(d.get("config"), dict):
        raise ValueError(f"{path}: a preset holds 'description', 'dataset_factory' and a 'config' object "
                         f"(unknown keys: {sorted(unknown)})")
    return d


def apply_preset(cfg: Config, name: str, sections: Optional[List[str]] = None) -> Optional[str]:
    """Set the preset's values on ``cfg`` (only ``sections`` if given); returns its dataset factory or None."""
    d = read_preset(name)
    values = {k: v for k, v in d["config"].items() if sections is None or k in sections}
    merged = cfg.to_dict()
    for section, kv in values.items():
        if section not in merged:
            raise KeyError(f"preset {name!r}: unknown config section '{section}' (model, objective, data, train, eval)")
        merged[section].update(kv)
    new = Config.from_dict(merged)   # validates the keys and converts lists to tuples
    for section in merged:
        setattr(cfg, section, getattr(new, section))
    return d.get("dataset_factory")


def config_or_preset(config: Optional[str], preset: Optional[str] = None):
    """``--config`` (a JSON config file or a preset name) and ``--preset``: the base :class:`Config`
    and the preset names still to apply to it (:func:`apply_preset`, which also gives the dataset factory)."""
    presets = [preset] if preset else []
    if not config:
        return Config(), presets
    if Path(config).is_file():
        return Config.load(config), presets
    if (PRESET_DIR / f"{config}.json").is_file():
        return Config(), [config] + presets
    raise FileNotFoundError(f"--config {config!r}: no such file and no preset of that name "
                            f"(presets: {', '.join(preset_names())})")
