"""Every TensorDict key the framework reads or writes, named once.

Training code reads only ``OBS``, ``ACTION``, ``REWARD`` and the model outputs. The ``SYSTEM``
sub-tree (which system a row came from, whether it is anomalous, whether its simulation went
unstable) travels with the data for evaluation and must never be read by a training loss.
"""

OBS = "observation"
ACTION = "action"
REWARD = "reward"
NEXT = "next"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
STEP_COUNT = "step_count"
BLANK = "blank"  # bool, a step intersad.probes.BlankPages blanked: the response it expects is none

SYSTEM = "system"
SYSTEM_INDEX = (SYSTEM, "index")  # int64, position of the system in its fleet
LABEL = (SYSTEM, "label")  # bool, True for an anomalous system (ground truth, eval only)
UNSTABLE = (SYSTEM, "unstable")  # bool, the system's simulation diverged and was frozen

EMBEDDING = "embedding"  # encoder output, one per system (sequence or vector)
RECONSTRUCTION = "reconstruction"  # InterSAD-T decoder output: the (s, a) sequence
REWARD_PRED = "reward_pred"  # InterSAD-R decoder output: the reward sequence

LOSS_SEN = "loss_sen"
LOSS_RECONSTRUCTION = "loss_reconstruction"
LOSS_REWARD = "loss_reward"
