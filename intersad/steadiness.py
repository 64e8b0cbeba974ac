"""How steadily normal systems answer a probe, label-free, and the gain of a trained probe chosen by it.

A faked response (a click more or fewer) shows where every normal system answers page after page
alike; a trained probe that holds its systems near a response threshold leaves each page to the
noise. ``steadiest_gain`` scales the probe's actions (``intersad.probes.ActionGain``) by the gain,
among a few, under which a normal fleet answers most steadily; ``tested_probe`` is the probe a
recipe then tests. It reads rewards of normal systems only, never labels.
"""

from __future__ import annotations

import torch

from intersad import keys
from intersad.evaluation import probe
from intersad.probes import ActionGain, blank_pages, is_blank


def steadiness(reward: torch.Tensor, every: int = 0) -> float:
    """The share of the probed pages (``reward [N, T]``; the blank pages of ``BlankPages(every)`` left
    out) on which a system's response is its own median over those pages and at least 1: a count
    that neither the page's noise moved nor is too low for a response fewer to show. 1: every
    normal system answers every page alike; a faked response either way then stands out."""
    held = reward if not every else reward[:, ~is_blank(torch.arange(reward.shape[1]), every)]
    median = held.median(dim=1, keepdim=True).values
    return ((held == median) & (held >= 1)).float().mean().item()


@torch.no_grad()
def steadiest_gain(policy, fleet, gains, every: int = 0, seed: int = 0) -> tuple[float, list[float]]:
    """The gain of ``gains`` under which ``fleet``'s systems (normal ones: label-free) answer ``policy``
    at that gain, with ``every``'s blank pages, most steadily (``steadiness``), and every gain's
    steadiness. Ties go to the gain nearest 1 (the probe as trained). Re-seeds ``fleet`` for every
    gain, so all meet the same systems and noise."""
    scores = []
    for gain in gains:
        fleet.set_seed(seed)
        td = probe(fleet, blank_pages(ActionGain(policy, gain), every))
        scores.append(round(steadiness(td[keys.NEXT, keys.REWARD].reshape(td.shape[0], -1), every), 4))
    best = min(range(len(gains)), key=lambda i: (-scores[i], abs(gains[i] - 1.0)))
    return float(gains[best]), scores


def tested_probe(policy, every: int = 0, gains=(1.0,), calibration=None, seed: int = 0):
    """``policy`` as a recipe tests it: its actions times a gain, then ``every``'s blank pages. With
    one gain, that gain; with several, the steadiest (``steadiest_gain``) on the normal fleet that
    ``calibration()`` builds (called only then). Returns the probe, the gain and every gain's
    steadiness (``None`` with one gain)."""
    gains = [float(g) for g in gains]
    if not gains:
        raise ValueError("tested_probe: gains must hold at least one gain")
    gain, scores = (gains[0], None) if len(gains) == 1 else steadiest_gain(policy, calibration(), gains, every, seed)
    return blank_pages(policy if gain == 1.0 else ActionGain(policy, gain), every), gain, scores
