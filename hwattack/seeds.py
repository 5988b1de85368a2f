"""Where every stream of episode seeds starts (a stream plays BASE, BASE + 1, ...), so that the
validation, a run's evaluation and the benchmarks never replay each other's episodes, and none of
them replays training's (seeded from the run seed and phase_seed)."""

VALIDATION = 900_000  # the episodes that choose the kept defender (validation.seed)
EVALUATION = 1_000_000  # a run's own evaluation table (evaluation.seed), and recordings
DEFENDER_QUALITY = 2_000_000  # benchmarks/defender_quality.py, benchmarks/switch_lag.py and benchmarks/platoon.py
SEARCH = 2_500_000  # the episodes a search-based attacker (hwattack.search) optimises on
COMPARE = 3_000_000  # hwattack compare
TRAINING_SEARCH = 4_000_000  # the schedule's searches (schedule.search_trials), plus a per-phase offset < 10^6

# Offsets from a run's seed inside training.
ATTACKER_ENVS = 10_000  # the attacker's envs (the defender's start at the seed itself)
ATTACKER_MODEL = 1  # the attacker's network initialisation (the defender's: the seed)
BEST_RESPONSE_PHASE = 0xB5  # compare's best response: training.phase_seed(seed, this)
SEARCH_PHASE = 0x5EA  # a round's search: training.phase_seed(seed, this + the phase's index)
