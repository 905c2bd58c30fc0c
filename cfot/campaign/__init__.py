"""A campaign: many seeded harbours, each run once, to measure where the controllers are safe.

- ``generate``: one scenario from its seed (routes, static and moving obstacles);
- ``feasibility``: what no controller could pass, and so is discarded before running;
- ``toml``: a drawn scenario as a scenario file that ``load_scenario`` reads back;
- ``outcome``: a run's features, figures and outcome (reached, failed, held);
- ``runner``: the scenarios in parallel processes, into ``campaign.csv``;
- ``report``: ``summary.md`` and ``outcomes.png`` from the rows.
"""
