"""viobench.leaderboard: the leaderboard (LEADERBOARD.md and a static index.html) and third-party submissions.

    viobench leaderboard [--results DIR ...] [--out DIR]          (viobench/cli_leaderboard.py)
    viobench submit --name N --trajectories DIR --meta meta.json [--results DIR] [--replace [--force]]

Modules (flat):

- `records`   loading records from results stores and entries folders, validated against `schema.json`
- `build`     the boards (one per dataset and protocol): rows = models, the columns, mCE, Markdown
- `figures`   per-corruption bars and the paper's Fig. 4 (`viobench.plots.fig4`) as PNG bytes
- `html`      the self-contained, sortable index.html
- `reference` the paper's reported figures (`reference/table*.csv`), shown apart and never ranked
- `site`      `write_leaderboard(sources, out)`: every file
- `meta`      a submission's meta.json: its schema (from `schema.json`'s `$defs/submission`) and limits
- `submit`    validating, scoring and storing submissions (docs/SUBMITTING.md)
- `demo`      synthetic records for tests (made-up numbers; never published)

Data: `schema.json` (JSON Schema, draft 2020-12, of ResultRecord v1), `entries/*.json` (the records the
project publishes, measured by `viobench run`), `reference/` (the paper's tables, as reported).
See docs/LEADERBOARD.md.
"""
