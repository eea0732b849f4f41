"""`python -m pipelines.run --help` teaches the presets and the mixture's settings before anything else."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _help() -> str:
    out = subprocess.run([sys.executable, "-m", "pipelines.run", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_help_lists_presets_and_moe_settings_before_any_scene_yaml():
    text = _help()
    for needle in ("experiment=tiny", "experiment=quick", "experiment=paper", "moe.num_experts", "moe.top_k",
                   "moe.lambda_aux", "expert=", "scene=", "seed=", "--cfg job"):
        assert needle in text, needle
    # the stock page dumps the composed config, the scene simulator's YAML first; ours must not
    # (every key the simulator has would appear as an indented "key: value" line)
    assert "simulator:" not in text
    last_setting = max(text.index(s) for s in ("moe.num_experts", "moe.top_k", "moe.lambda_aux"))
    assert last_setting < text.index("== Configuration groups")


def test_help_figures_match_the_presets():
    """The help quotes the presets' step counts; they must be the ones the YAML sets."""
    import yaml

    text = _help()
    quick = yaml.safe_load((ROOT / "conf/experiment/quick.yaml").read_text())
    paper = yaml.safe_load((ROOT / "conf/experiment/paper.yaml").read_text())
    assert f"{quick['train']['pretrain']['steps']} pretrain + {quick['train']['finetune']['steps']} finetune" in text
    assert f"M={quick['moe']['num_experts']} dense" in text
    assert f"M={paper['moe']['num_experts']} experts" in text
