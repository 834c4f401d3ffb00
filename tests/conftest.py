"""Shared test helpers.  Campaign helpers: ``toy_campaign`` writes a small toy campaign TOML."""
from __future__ import annotations

import os

# Small-matrix linear algebra: single-threaded OpenBLAS (see verification/cli.py).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import textwrap

import pytest

TOY_CAMPAIGN = """\
name = "{name}"
vehicle = "reference"
controller = "lqr"
trials = {trials}
seed = {seed}
batch = {batch}
duration = {duration}
trial_fn = "{trial_fn}"
[uncertainty]
"chassis.mass" = {{ dist = "normal", rel_sigma = 0.05 }}
"chassis.com[2]" = {{ dist = "uniform", rel_halfwidth = 0.05 }}
"ground.friction" = {{ dist = "uniform", low = 0.6, high = 1.0 }}
"control.delay_samples" = {{ dist = "choice", values = [0, 1] }}
"push.impulse" = {{ dist = "uniform", low = 0.0, high = 0.3 }}
[requirements]
{requirements}
[simulation]
{simulation}
"""


@pytest.fixture
def toy_campaign(tmp_path):
    """``toy_campaign(**fields) -> Path`` of a toy campaign TOML in tmp_path (verification.testing)."""
    def make(name="toy", trials=24, seed=12345, batch=7, duration=8.0, trial_fn="verification.testing:toy_oscillator",
             requirements="", simulation="", extra=""):
        text = TOY_CAMPAIGN.format(name=name, trials=trials, seed=seed, batch=batch, duration=duration,
                                   trial_fn=trial_fn, requirements=textwrap.dedent(requirements),
                                   simulation=textwrap.dedent(simulation)) + textwrap.dedent(extra)
        path = tmp_path / f"{name}.toml"
        path.write_text(text)
        return path
    return make
