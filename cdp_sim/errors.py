"""Error types of the simulator; the CLIs turn them into one line naming the file and the problem."""


class ConfigError(ValueError):
    """A config or connector file is invalid. ``str(err)`` names the file and the field."""

    def __init__(self, source: str, problem: str):
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")

    def __reduce__(self):  # rebuilt from both fields, so a worker process can raise it
        return type(self), (self.source, self.problem)
