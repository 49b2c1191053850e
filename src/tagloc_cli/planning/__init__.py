"""``tagloc plan-tags``: where a laser-only filter goes blind along a route, and the fewest wall
tags that keep its predicted drift below a target (see ``plan.plan_tags``)."""

from tagloc_cli.planning.plan import PlanOptions, PlanResult, Stretch, plan_tags

__all__ = ["PlanOptions", "PlanResult", "Stretch", "plan_tags"]
