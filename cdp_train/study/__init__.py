"""The study: the paper's experiments reproduced in simulation, stage by stage, resumably.

A study is one TOML file (``studies/<name>.toml`` beside this package, or any path) read into a
``StudyConfig`` (config), run stage by stage by ``Study`` (stages) on the protocol's connectors,
policies and seeds (protocol), and written up as the paper's tables, ``summary.json`` and plots (tables).
``cdp-study`` (cli) runs one.
"""
