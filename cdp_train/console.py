"""The console scripts of the train extra. Each loads its command only as it runs, so that an install without
the extra answers in one line (``cdp_sim.extras``) instead of a traceback."""

from cdp_sim.extras import run_command


def cdp_train() -> None:
    run_command("cdp-train", "cdp_train.cli:main")


def cdp_study() -> None:
    run_command("cdp-study", "cdp_train.study.cli:main")
