"""One spelling per option across the ``mopp`` commands; the old spellings stay as hidden aliases.

============================  ==================================  ====================================
what                          the spelling                        old spellings (hidden, still work)
============================  ==================================  ====================================
the ends of a plan            ``--plan START:GOAL``               ``--start S --goal G`` (plan, demo,
                                                                  pareto)
a plan read from a file       ``--plan-file FILE``                ``--plan FILE`` (export, plot)
every route in the table      ``--all-routes``                    ``--all`` (plan)
no progress bar               ``--no-progress``                   ``--quiet`` (synth)
============================  ==================================  ====================================

``--start``/``--end`` now mean frames only (``mopp replay``, ``mopp slam-offline``). ``mopp pareto
--all-paths`` keeps its name: it asks the search for equal-cost ties too (``pareto_paths(all_paths=True)``),
which is not the table's ``--all-routes``.

>>> import argparse
>>> parser = argparse.ArgumentParser()
>>> add_plan_argument(parser)
>>> plan_ends(parser, parser.parse_args(["--plan", "3:17"]))
('3', '17')
>>> plan_ends(parser, parser.parse_args(["--start", "3", "--goal", "17"]))
('3', '17')
>>> split_plan("49.01,8.42:49.02,8.43")
('49.01,8.42', '49.02,8.43')
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

PLAN_METAVAR = "START:GOAL"
DEFAULT_ROUTES = 8  # rows of the plan table unless --all-routes (mopp plan, mopp demo)


def split_plan(text: str) -> tuple[str, str]:
    """``"START:GOAL"`` -> ``("START", "GOAL")``; ValueError with one line when it is not that."""
    start, sep, goal = text.partition(":")
    if not sep or not start.strip() or not goal.strip() or ":" in goal:
        raise ValueError(f"--plan takes START:GOAL, e.g. 3:17, got {text[:40]!r}")
    return start.strip(), goal.strip()


def add_plan_argument(parser: argparse.ArgumentParser, help: str = "start and goal keyframe ids, e.g. 3:17",
                      start_type: Callable[[str], object] = str) -> None:
    """``--plan START:GOAL``, with the old ``--start``/``--goal`` as hidden aliases (:func:`plan_ends` joins
    them). ``start_type`` converts each end of either spelling."""
    parser.add_argument("--plan", metavar=PLAN_METAVAR, help=help)
    parser.add_argument("--start", type=start_type, help=argparse.SUPPRESS)
    parser.add_argument("--goal", type=start_type, help=argparse.SUPPRESS)
    parser.set_defaults(plan_start_type=start_type)


def plan_ends(parser: argparse.ArgumentParser, args: argparse.Namespace,
              required: bool = True) -> tuple[object, object] | None:
    """The (start, goal) of ``--plan`` or of the old ``--start``/``--goal``; a usage error (argparse's exit
    2 with one line) when both spellings or only one end are given, or none when ``required``."""
    old = (args.start, args.goal)
    if args.plan is not None:
        if old != (None, None):
            parser.error("give --plan START:GOAL or the old --start/--goal, not both")
        try:
            start, goal = split_plan(args.plan)
            convert = getattr(args, "plan_start_type", str)
            return convert(start), convert(goal)
        except (ValueError, argparse.ArgumentTypeError) as exc:
            parser.error(str(exc))
    if None not in old:
        return old
    if old != (None, None):
        parser.error("--start and --goal go together; better: --plan START:GOAL")
    if required:
        parser.error("the following arguments are required: --plan START:GOAL")
    return None


def add_all_routes_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """``--all-routes``, with the old ``--all`` as a hidden alias."""
    parser.add_argument("--all-routes", action="store_true", help=help)
    parser.add_argument("--all", dest="all_routes", action="store_true", help=argparse.SUPPRESS)


def add_no_progress_argument(parser: argparse.ArgumentParser, help: str = "no progress bar") -> None:
    """``--no-progress``, with the old ``--quiet`` as a hidden alias."""
    parser.add_argument("--no-progress", action="store_true", help=help)
    parser.add_argument("--quiet", dest="no_progress", action="store_true", help=argparse.SUPPRESS)


def add_plan_file_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """``--plan-file FILE``, with the old ``--plan FILE`` as a hidden alias."""
    parser.add_argument("--plan-file", metavar="FILE", help=help)
    parser.add_argument("--plan", dest="plan_file", help=argparse.SUPPRESS)


def add_namespace_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup,
                           flag: str = "--namespace") -> None:
    """The bus namespace a tool talks to: the services' and ``mopp up``'s ``--namespace`` (env
    ``MOPP_NAMESPACE``), a vehicle or fleet name (``mopp.client.keyspace_from_args`` reads it)."""
    from shared.keys import ENV_NAMESPACE, PREFIX, namespace_argument  # dataclasses: not for mopp pareto

    parser.add_argument(flag, dest="bus_namespace", default=os.environ.get(ENV_NAMESPACE, PREFIX),
                        type=namespace_argument, metavar="NAME",
                        help=f"bus namespace of the stack (a vehicle or fleet name; default %(default)s; "
                             f"env {ENV_NAMESPACE})")
