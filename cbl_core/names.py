"""The project's names and seed streams, each defined once, in a module light enough for
the CLI to import before anything heavy: task ids, method names, the seed range, and the
IC seed streams that keep demonstrations, training, validation, evaluation and the
bootstrapping study from ever sharing an initial condition.
"""
from __future__ import annotations

TASK_IDS = ("CBL-DrawerPull-v0", "CBL-CubePushSimple-v0", "CBL-CubePushDifficult-v0", "CBL-CubePushShelf-v0")

# Table I: the GMM alone, plain SAC, and SAC-GMM unconstrained, with baseline poses, with
# HAP, and with HAP and this project's tool-clearance check (actors/methods.py).
METHODS = ("gmm", "sac", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap", "sac-gmm-hap-clearance")
LEARNING = ("sac", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap", "sac-gmm-hap-clearance")

# The settings every method of a Table I row trains under (actors.skill_episode.default_config,
# learner.configs.sac_config): "project", this project's narrow exploration with the tool
# check in both constraints; "paper", exploration as wide as the paper's with the paper's
# constraint, in training only.
SETTINGS = ("project", "paper")
# The constraint's modes (hap/roadmap.py): the paper's membership of the nearest grid pose,
# or this project's membership within the threshold with the tool-clearance check.
CONSTRAINT_MODES = ("paper", "clearance")
# How a skill's predicted poses become joint targets (actors.skill_episode.EpisodeConfig's
# `execution`): the IK solution nearest the arm's configuration, or, for HAP's methods,
# the one nearest the roadmap's configuration at the nearest roadmap pose (its IK branch).
EXECUTIONS = ("nearest-ik", "roadmap")
# Table I's columns under each: the project's table keeps the five it was measured with
# (there sac-gmm-hap already checks the tool).
TABLE1_METHODS = {"project": ("gmm", "sac", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap"),
                  "paper": ("gmm", "sac", "sac-gmm", "sac-gmm-baseline-poses", "sac-gmm-hap",
                            "sac-gmm-hap-clearance")}

MAX_SEED = 2**31 - 1  # seeds are in [0, MAX_SEED] (what ManiSkill's reset accepts)

# IC seed streams by purpose. Demonstrations use seeds 0..999 (cbl demos --seed 0).
TRAIN_ICS = 1_000_000  # + 100_003 x run seed + episode
VALIDATION_ICS = 30_000_000  # + 1_013 x run seed + i: choosing the best policy during training
EVAL_ICS = 50_000_000  # + 1_009 x seed + i: cbl eval
BOOTSTRAP_RANDOM_ICS = 70_000_000  # cbl experiment bootstrap: random new ICs
BOOTSTRAP_SEARCH_ICS = 80_000_000  # cbl experiment bootstrap: searched for ICs pi-hat fails
# Observation noise of an episode: its own stream, seeded from the episode's IC seed plus
# this (noise_seed), so that the noise never repeats the IC's draws.
OBSERVATION_NOISE_OFFSET = 7919
# `cbl actors` without --seed: a base seed from the process id (actor_base_seed).
PID_SEED_FACTOR, PID_SEED_RANGE = 7919, 100_000


def train_ic_seed(seed: int, episode: int) -> int:
    return (TRAIN_ICS + 100_003 * int(seed) + int(episode)) % (MAX_SEED + 1)


def validation_ic_seed(seed: int, i: int) -> int:
    return (VALIDATION_ICS + 1_013 * int(seed) + int(i)) % (MAX_SEED + 1)


def eval_ic_seed(seed: int, i: int) -> int:
    return (EVAL_ICS + 1_009 * int(seed) + int(i)) % (MAX_SEED + 1)


def noise_seed(ic_seed: int) -> int:
    """The seed of an episode's observation noise, from its IC seed."""
    return int(ic_seed) + OBSERVATION_NOISE_OFFSET


def actor_base_seed(pid: int) -> int:
    """`cbl actors`' base seed when none is given: different for each process."""
    return (int(pid) * PID_SEED_FACTOR) % PID_SEED_RANGE
