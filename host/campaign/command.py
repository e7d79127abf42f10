"""`tmrctl campaign SPEC.toml`: a Monte Carlo campaign on an embedded Dask cluster or on
an existing one (``--scheduler``); rows to Parquet as batches finish, a summary, and
report.html."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from tmrctl.firmware.cli import args as cliargs
from tmrctl.host.campaign import report as campaign_report
from tmrctl.host.campaign import runner as campaign
from tmrctl.host.campaign import spec as campaign_spec

PROG = "tmrctl campaign"


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return v


def parser() -> argparse.ArgumentParser:
    p = cliargs.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("spec", nargs="?", metavar="SPEC.toml", help="the campaign spec")
    p.add_argument("--example", action="store_true", help="print a commented spec and exit")
    p.add_argument("--runs", type=_positive_int, help="override the spec's number of runs")
    p.add_argument("--out", metavar="DIR", help="results folder (default runs/campaign-<time>)")
    p.add_argument("--workers", type=_positive_int,
                   help="worker processes of the embedded cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--resume", action="store_true",
                   help="finish the campaign in --out: run only what it does not hold")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    return p


class Progress:
    """A progress bar with ETA and the running failure count (tqdm on stderr)."""

    def __init__(self) -> None:
        self.bar: Any = None

    def __call__(self, done: int, total: int, failures: int) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, initial=done, unit="run", file=sys.stderr,
                            dynamic_ncols=True, disable=None)
        self.bar.n = done
        self.bar.set_postfix(failed=failures, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    if a.example:
        sys.stdout.write(campaign_spec.EXAMPLE)
        return 0
    if a.spec is None:
        print(f"{PROG}: error: a SPEC.toml is required (see --example)", file=sys.stderr)
        return 2
    try:
        spec = campaign_spec.load(a.spec)
        if a.runs is not None:
            spec = spec.with_runs(a.runs)
        if a.scheduler is not None:
            campaign.check_address(a.scheduler)
        out = Path(a.out) if a.out else Path("runs") / time.strftime("campaign-%Y%m%d-%H%M%S")
        campaign.prepare_out(out, spec, a.resume)
    except (campaign_spec.SpecError, campaign.CampaignError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    client = cluster = None
    bar = Progress()
    try:
        client, cluster = campaign.connect(a.scheduler, a.workers)
        written = campaign.execute(spec, out, client, bar)
    except campaign.CampaignError as e:
        bar.close()
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        bar.close()
        print(f"{PROG}: interrupted; finished batches are in {out}; --resume continues",
              file=sys.stderr)
        return 130
    finally:
        bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    wall = time.monotonic() - t0
    rows = list(campaign.iter_rows(out))
    summary = campaign_report.summarize(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json) + "\n")
    print(campaign_report.format_summary(summary))
    if not a.no_report:
        campaign_report.write_html(out, rows, summary)
    print(f"{written} runs in {wall:.1f} s; {len(rows)} rows in {out}/{campaign.RESULTS}"
          + ("" if a.no_report else ", report.html"))
    return 0


def _json(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    raise SystemExit(main())
