"""viobench.leaderboard: the leaderboard (LEADERBOARD.md and a static index.html) and third-party submissions.

    viobench leaderboard [--results DIR ...] [--out DIR]          (viobench/cli_leaderboard.py)
    viobench submit --name N --trajectories DIR --meta meta.json [--results DIR] [--replace [--force]]

Modules (flat):

- `records`   loading records from results stores and entries folders, validated against `schema.json`
- `entries_archive` the published records as one tar.gz in the wheel, unpacked once into the cache
- `build`     the boards (one per protocol, and per dataset group for other records): rows, ranks, runs table
- `units`     a board's grid and each model's cells on it as (sequence, seed, condition) arrays
- `rowfigures` the figures of a row (which cells each needs), mCE and relative mCE, the columns
- `stats`     cluster-bootstrap intervals over (sequence, seed) units, ImageNet-C's mCE, the paired test, formats
- `values`    a table cell (number, interval, "failed", missing) and a column
- `captions`  a board's caption: protocol, grid, and how figures, intervals, ranks and mCE are defined
- `markdown`  LEADERBOARD.md (every text from records escaped)
- `figures`   per-corruption bars and the paper's Fig. 4 (`viobench.plots.fig4`) as PNG bytes
- `profiles`  each model's robustness profile per board (`viobench.plots.robustness_profile`), `profiles/*.png`
- `html`      the self-contained, sortable index.html
- `reference` the paper's reported figures (`reference/table*.csv`), shown apart and never ranked
- `site`      `write_leaderboard(sources, out)`: every file
- `meta`      a submission's meta.json: its schema (from `schema.json`'s `$defs/submission`) and limits
- `submit`    validating, scoring and storing submissions (docs/SUBMITTING.md)
- `demo`      synthetic records for tests (made-up numbers; never published)

Data: `schema.json` (JSON Schema, draft 2020-12, of ResultRecord v1), `entries/*.json` (the records the
project publishes, measured by `viobench run`; a wheel carries them as `entries.tar.gz`), `reference/` (the
paper's tables, as reported).
See docs/LEADERBOARD.md.
"""
