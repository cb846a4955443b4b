"""``cdp-inspect``: check episode files (sim logs or real bags) and summarize what they hold."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from cdp_data.errors import EpisodeFileError, TopicMapError
from cdp_data.mcap_reader import read_episode
from cdp_data.topics import DEFAULT_TOPIC_MAP, load_topic_map


@click.command()
@click.argument("episodes", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--topic-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="TOML file mapping the topic contract onto this recording's topic names.")
def main(episodes: tuple[Path, ...], topic_map: Path | None) -> None:
    """Read each episode through the topic contract; print its streams, or one error line per bad file."""
    try:
        mapping = load_topic_map(topic_map) if topic_map else DEFAULT_TOPIC_MAP
    except TopicMapError as err:
        click.echo(f"cdp-inspect: error: {err}", err=True)
        sys.exit(2)
    bad = 0
    for path in episodes:
        try:
            episode = read_episode(path, mapping)
        except EpisodeFileError as err:
            click.echo(f"cdp-inspect: error: {err}", err=True)
            bad += 1
            continue
        duration = (episode.end_ns - episode.start_ns) / 1e9
        meta = episode.metadata
        facts = ", ".join(f"{k}={meta[k]}" for k in ("connector", "seed", "controller", "outcome",
                                                      "termination_reason") if k in meta)
        click.echo(f"{path}: {duration:.2f} s{'; ' + facts if facts else ''}")
        for key, stream in sorted({**episode.series, **episode.images}.items()):
            n = len(stream.stamps_ns)
            rate = (n - 1) / ((stream.stamps_ns[-1] - stream.stamps_ns[0]) / 1e9) if n > 1 else 0.0
            click.echo(f"  {key:20s} {mapping.topic(key):34s} {n:6d} msgs  {rate:7.1f} Hz")
        if episode.recovery:
            click.echo(f"  {'warning' if episode.cut_short else 'note'}: {episode.recovery}")
    if bad:
        sys.exit(1)


if __name__ == "__main__":
    main()
