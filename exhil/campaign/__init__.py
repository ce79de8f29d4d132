"""Robustness campaigns: `exhil campaign`.

A campaign file (campaigns/*.toml) draws machines from distributions of tolerances and runs each of them
with every scenario and controller it lists; the samples run on Dask (exhil/running/engine.py), rows stream into
a table, and a report gives per controller and scenario the spread of RMSE and MAXE, the failure rate and
the worst samples, each rerun alone with `exhil run --sample CAMPAIGN:K`.

- spec.py    the campaign file, its distributions and the samples they give (seeded by index)
- runner.py  one sample: the job a worker gets and the row it returns
- table.py   the results table (CSV, streamed, resumable)
- driver.py  running the missing samples through the engine, with progress
- report.py  Markdown and PNG
- benchmark.py `exhil campaign --benchmark`: samples/s on 1 and 2 workers, the engine's overhead
- cli.py     the command
"""

from exhil.campaign.spec import Campaign, Sample, load_campaign

__all__ = ["Campaign", "Sample", "load_campaign"]
