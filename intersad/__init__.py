"""InterSAD: interactive system-wise anomaly detection, composed from TorchRL parts.

The library face: what a script needs to build a fleet, search a probe and screen, importable
from ``intersad`` itself. Each name resolves on first use (``import intersad`` imports neither
torch nor MuJoCo; ``intersad.make_fleet`` imports its module then):

- ``make_fleet(env, **kwargs)``, ``body(value)``, ``defect(value, body_name=None)``,
  ``detector(value)``: a fleet, a body, a defect or a detector by short name, MJCF path or list of
  edits (``components.registry``);
- ``SensitivityProxy``, ``PartSensitivity``, ``SignalToNoise``: label-free objectives of a probe
  (``intersad.sensitivity``);
- ``search_probe``, ``SearchSchedule``: the probe search (``intersad.probe_search``);
- ``screen``: probe, rank and write ``scores.csv`` / ``ranking.png`` (``intersad.screening``);
- ``Method``, ``evaluate``: the test protocol (``intersad.evaluation``); ``detection_metrics``
  (``intersad.metrics``);
- ``load_fleet(path, env, seed=0)``: a directory of MJCF files or a YAML fleet (``components.cli``);
- ``load_method(checkpoint, detector=None)``: the method a run's checkpoint holds;
- ``__version__``: the installed distribution's version.

A fleet of 20 cheetahs, 10% of them carrying the cheetah's shipped defect (thicker limbs):

>>> import intersad
>>> fleet = intersad.make_fleet("cheetah", num_systems=20, anomaly_ratio=0.1, seed=0)
>>> fleet.num_systems, int(fleet.labels.sum())
(20, 2)

A body, and a defect of one part (``env.defect``'s list of edits, or a shipped defect's name):

>>> cheetah = intersad.body("cheetah")
>>> cheetah.name, cheetah.action_dim
('cheetah', 6)
>>> intersad.defect([{"kind": "actuator", "field": "gear", "names": ["bthigh"], "scale": 0.5}])
Defect(actuator_gear(['bthigh'], scale=0.5), name='defect')
>>> intersad.defect("thick_cheetah").name
'thick_cheetah'

A probe searched for the sensitivity proxy (random perturbations of the nominal cheetah, found by
an iForest; ``batch_iforest`` is fitted in its place, the same kind, faster), label-free:

>>> proxy = intersad.SensitivityProxy(cheetah, num_normal=20, per_group=5, draws=1, horizon=10,
...                                   detectors={"iforest": intersad.detector("iforest")},
...                                   surrogates={"iforest": intersad.detector("batch_iforest")})
>>> schedule = intersad.SearchSchedule(initial=4, generations=1, population=3, elites=2, finalists=0)
>>> found = intersad.search_probe(proxy, horizon=10, action_dim=cheetah.action_dim, schedule=schedule,
...                               progress=False)
>>> found.detector, len(found.history), tuple(found.probe.actions.shape), 0 <= found.score <= 1
('iforest', 2, (10, 6), True)

Screening the fleet with it writes the ranking into a directory; given labels, the metrics too:

>>> import pathlib, tempfile
>>> out = pathlib.Path(tempfile.mkdtemp())
>>> method = intersad.Method("searched", found.probe, intersad.detector("iforest"), feature="response")
>>> result = intersad.screen(fleet, method, out, labels=fleet.labels.tolist(), top_k=3)
>>> sorted(p.name for p in out.iterdir()), len(result["top"]), sorted(result["metrics"])
(['ranking.png', 'scores.csv'], 3, ['ap', 'precision_at_n', 'roc_auc'])

The test protocol: every method on fresh test fleets, one per repeat:

>>> results = intersad.evaluate([method], lambda seed: intersad.make_fleet(
...     "cheetah", num_systems=20, anomaly_ratio=0.1, seed=seed), repeats=2, progress=False)
>>> len(results["searched"]["repeats"]), "roc_auc_mean" in results["searched"]["summary"]
(2, True)
>>> intersad.detection_metrics([0, 0, 1, 0], [0.1, 0.2, 0.9, 0.3])
{'roc_auc': 1.0, 'ap': 1.0, 'precision_at_n': 1.0}

A fleet of your own from a file (``intersad screen``'s FLEET), probed under a run's ``env`` settings:

>>> _ = (out / "fleet.yaml").write_text("systems:\\n  - {name: ok, repeat: 18, label: 0}\\n"
...                                     "  - {name: thick, repeat: 2, label: 1, defect: thick_cheetah}\\n")
>>> mine, names, labels = intersad.load_fleet(out / "fleet.yaml", {"body": "cheetah", "horizon": 10})
>>> mine.num_systems, names[-2:], labels.count(True)
(20, ['thick_0', 'thick_1'], 2)
>>> import shutil; shutil.rmtree(out)

The face imports lazily: ``intersad/`` never imports ``components/`` at import time (the
framework takes built objects; ``tests/test_screening.py``), this module only on attribute access.
"""

import os

# InterSAD never renders: without this, importing dm_control probes for an OpenGL window system and
# warns on every headless machine (GLFWError: DISPLAY missing). A user who renders sets MUJOCO_GL.
os.environ.setdefault("MUJOCO_GL", "disable")

DISTRIBUTION = "intersad"  # pyproject.toml's [project] name

#: name -> the module it lives in, imported on first access
_LAZY = {
    "make_fleet": "components.registry",
    "body": "components.registry",
    "defect": "components.registry",
    "SensitivityProxy": "intersad.sensitivity",
    "PartSensitivity": "intersad.sensitivity",
    "SignalToNoise": "intersad.signal_to_noise",
    "Diagnosis": "intersad.diagnosis",
    "search_probe": "intersad.probe_search",
    "SearchSchedule": "intersad.probe_search",
    "screen": "intersad.screening",
    "Method": "intersad.evaluation",
    "evaluate": "intersad.evaluation",
    "detection_metrics": "intersad.metrics",
    "load_fleet": "components.cli",
}

__all__ = sorted([*_LAZY, "detector", "load_method", "__version__"])


def detector(value):
    """An unfitted detector from a config value: a short name (``iforest``, ``lof``, ``ocsvm``,
    ``batch_iforest``; PyOD's with the ``[pyod]`` extra), ``{name: iforest, n_estimators: 300}`` or
    ``{_target_: module.Class, ...}`` (``components.registry.build("detector", value)``).

    >>> import intersad
    >>> type(intersad.detector("lof")).__name__, intersad.detector({"name": "iforest", "n_estimators": 50}).n_estimators
    ('LOF', 50)
    """
    from components import registry

    return registry.build("detector", value)


def load_method(checkpoint, detector=None):
    """The ``Method`` a run's checkpoint (``checkpoints/<method>/seed<S>/checkpoint.pt``) holds: its
    probe, encoder and detector, ``detector`` (a config value, as ``intersad.detector`` takes) if given,
    else the one its probe search chose, else its run's ``test.detector``. The file is read as data
    only (``intersad.checkpoint.load_checkpoint``), checked before anything in it is built.

    >>> import pathlib, tempfile, torch
    >>> import intersad
    >>> from intersad.checkpoint import Checkpointer
    >>> from intersad.probes import OpenLoopSequence
    >>> config = {"env": {"body": "cheetah"}, "test": {"detector": "iforest", "feature": "response"}}
    >>> directory = pathlib.Path(tempfile.mkdtemp())
    >>> saved = Checkpointer(directory / "seed0", body="cheetah", config=config)
    >>> saved.save(iteration=1, modules={"policy": OpenLoopSequence(torch.zeros(10, 6))}, optimizers={}, done=True,
    ...            extra={"detector": "lof"})
    >>> method = intersad.load_method(saved.path)
    >>> type(method.detector).__name__, method.feature, tuple(method.probe.actions.shape)
    ('LOF', 'response', (10, 6))
    >>> type(intersad.load_method(saved.path, detector="ocsvm").detector).__name__
    'OCSVM'
    >>> import shutil; shutil.rmtree(directory)
    """
    from components.cli import checkpoint_method
    from intersad.checkpoint import load_checkpoint

    return checkpoint_method(load_checkpoint(checkpoint), detector)


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version(DISTRIBUTION)
        except PackageNotFoundError:  # run from a source tree that was never installed
            value = "0+unknown"
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # resolved once
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
