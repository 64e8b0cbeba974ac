"""The paper's defects, transferred to the dm_control bodies, plus one for the hopper.

- thick_cheetah: all 8 capsules (torso, head, thighs, shins, feet) radius .046 -> .050, as the paper.
- thick_walker: +5 mm radius on torso, thighs, legs and feet, as the paper (dm_control's walker
  torso is .07 and its feet .05, where pybullet's were .05 and .06).
- thick_quadruped: the 12 leg capsules 10% thicker: thighs .08 -> .088 as the paper's Ant legs;
  dm_control's shins (.065) and feet (.055) are thinner than Ant's and get the same ratio.
- thick_hopper (not in the paper): all 6 capsules 10% thicker, the quadruped's ratio.
- thick_ant: the paper's Ant defect on dm_control's Ant: the 12 leg capsules (aux, leg and ankle
  of each leg) radius .08 -> .088.

UNSEEN (below): defects that are not radius changes, for measuring generalisation only.
SINGLE_PART (below): defects of one part (one actuator, joint or geom, or one limb), likewise.

Mass follows the fleet's ``mass`` setting (density-consistent by default: thicker is heavier).
"""

from __future__ import annotations

from intersad.defect_edits import Defect, actuator_gear, geom_density, geom_radius, joint_damping, joint_stiffness

_LEGS = [f"{part}_{leg}" for leg in ("front_left", "front_right", "back_right", "back_left")
         for part in ("thigh", "shin", "foot")]

THICK_CHEETAH = Defect(
    geom_radius(["torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"], value=0.050),
    name="thick_cheetah",
)
THICK_WALKER = Defect(
    geom_radius(["torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot"], add=0.005),
    name="thick_walker",
)
THICK_HOPPER = Defect(geom_radius(["torso", "nose", "pelvis", "thigh", "calf", "foot"], scale=1.1), name="thick_hopper")
THICK_QUADRUPED = Defect(geom_radius(_LEGS, scale=1.1), name="thick_quadruped")
_ANT_LEGS = [f"{leg}_{part}_geom" for leg in ("front_left", "front_right", "back_right", "back_left")
             for part in ("aux", "leg", "ankle")]
THICK_ANT = Defect(geom_radius(_ANT_LEGS, value=0.088), name="thick_ant")

THICK = (THICK_CHEETAH, THICK_WALKER, THICK_HOPPER, THICK_QUADRUPED, THICK_ANT)  # each body's default defect

# ---------------------------------------------------------------------------- unseen-defect set
# Defects that are not radius changes (actuator wear, damped or stiff joints, heavier parts), for
# measuring generalisation only: the method is tuned on the thick defects above and on normal fleets,
# then measured on these. Each is calibrated so that one shared uniform random sequence (RS-iForest
# on the response s_1..s_T, 1000 systems, 10% defective, the body's preset noise) has a median ROC-AUC
# of .6-.8 over 20 sequences: `python benchmarks/calibrate_defects.py` (docs/results.md, "Unseen-defect set").
UNSEEN = [  # (body, defect)
    ("cheetah", Defect(actuator_gear(["bthigh", "bshin", "bfoot"], scale=0.87), name="weak_back_actuators_cheetah")),
    ("cheetah", Defect(joint_damping(["fthigh", "fshin", "ffoot"], scale=1.7), name="damped_front_joints_cheetah")),
    ("cheetah", Defect(geom_density(["torso", "head"], scale=1.5), name="heavy_torso_cheetah")),
    ("walker", Defect(actuator_gear(["right_hip", "right_knee", "right_ankle"], scale=0.85),
                      name="weak_right_leg_walker")),
    ("walker", Defect(joint_damping(["right_knee", "left_knee"], add=0.5), name="damped_knees_walker")),
    ("walker", Defect(geom_density(["torso"], scale=1.3), name="heavy_torso_walker")),
    ("hopper", Defect(actuator_gear(["hip", "knee"], scale=0.85), name="weak_hip_knee_hopper")),
    ("hopper", Defect(joint_stiffness(["knee", "ankle"], add=20.0), name="stiff_knee_ankle_hopper")),
    ("hopper", Defect(geom_density(["torso"], scale=1.8), name="heavy_torso_hopper")),
    ("ant", Defect(actuator_gear(["front_left_hip", "front_left_ankle"], scale=0.8), name="weak_front_left_leg_ant")),
    ("ant", Defect(joint_damping(["back_right_hip", "back_right_ankle", "back_left_hip", "back_left_ankle"], scale=1.7),
                   name="damped_back_legs_ant")),
]

# ------------------------------------------------------------------------ single-part defect set
# A real fleet's defects are mostly local: one worn motor, one stiff joint, one heavier limb. Each
# defect below edits one element (or the three geoms of one ant leg), for measuring generalisation
# only, like UNSEEN. Calibrated as UNSEEN is, to what one shared random sequence reveals (RS-iForest
# on the response, 1000 systems, 10% defective, the body's preset noise; 20 sequences): a median of
# .60-.75 and a best of >= .80, `python benchmarks/calibrate_defects.py --set single_part`. The
# measured median / best of each is in the comment beside it.
SINGLE_PART = [  # (body, defect)
    ("cheetah", Defect(actuator_gear(["bthigh"], scale=0.8), name="weak_bthigh_cheetah")),  # .685 / .888
    ("cheetah", Defect(joint_damping(["fshin"], scale=1.85), name="damped_fshin_cheetah")),  # .730 / .899
    ("cheetah", Defect(joint_stiffness(["ffoot"], scale=1.5), name="stiff_ffoot_cheetah")),  # .696 / .925
    ("cheetah", Defect(geom_density(["bthigh"], scale=2.15), name="heavy_bthigh_cheetah")),  # .732 / .811
    ("walker", Defect(actuator_gear(["left_knee"], scale=0.8), name="weak_left_knee_walker")),  # .605 / .878
    ("walker", Defect(joint_damping(["right_hip"], add=0.5), name="damped_right_hip_walker")),  # .647 / .956
    ("walker", Defect(geom_radius(["right_thigh"], scale=1.3), name="thick_right_thigh_walker")),  # .741 / .938
    ("walker", Defect(geom_density(["left_foot"], scale=3.3), name="heavy_left_foot_walker")),  # .616 / .921
    ("hopper", Defect(geom_density(["calf"], scale=4.0), name="heavy_calf_hopper")),  # .612 / .814
    ("hopper", Defect(joint_stiffness(["knee"], add=14.0), name="stiff_knee_hopper")),  # .666 / .893
    ("hopper", Defect(actuator_gear(["ankle"], scale=0.55), name="weak_ankle_hopper")),  # .668 / .802
    ("hopper", Defect(joint_damping(["hip"], scale=10.0), name="damped_hip_hopper")),  # .652 / .905
    ("ant", Defect(actuator_gear(["back_left_hip"], scale=0.78), name="weak_back_left_hip_ant")),  # .718 / .826
    ("ant", Defect(joint_damping(["front_right_ankle"], scale=3.0),
                   name="damped_front_right_ankle_ant")),  # .631 / .827
    ("ant", Defect(geom_radius(["front_left_ankle_geom"], scale=1.3),
                   name="thick_front_left_ankle_ant")),  # .723 / .901
    ("ant", Defect(geom_density([f"back_right_{part}_geom" for part in ("aux", "leg", "ankle")], scale=1.7),
                   name="heavy_back_right_leg_ant")),  # .716 / .898
]
