"""Error types of the data pipeline. The CLIs print ``str(err)``: one line naming the file and the problem."""

from pathlib import Path


class EpisodeFileError(ValueError):
    """An episode file cannot be read as asked (corrupt, truncated beyond use, missing topic, bad values)."""

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class TopicMapError(ValueError):
    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")
