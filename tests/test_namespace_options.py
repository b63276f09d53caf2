"""``--namespace`` and ``MOPP_NAMESPACE`` mean the same for the services, the tools and the router."""

from __future__ import annotations

import argparse

import pytest

from mopp.client import add_namespace_argument, keyspace_from_args
from shared.keys import ENV_NAMESPACE, KeySpace
from shared.router import namespaces
from shared.runtime import add_runtime_arguments, keyspace_of


def parsed(add, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


def test_services_and_tools_take_the_namespace_from_the_flag_then_the_environment(monkeypatch):
    monkeypatch.delenv(ENV_NAMESPACE, raising=False)
    assert keyspace_of(parsed(add_runtime_arguments, [])) == KeySpace() == keyspace_from_args(
        parsed(add_namespace_argument, []))
    monkeypatch.setenv(ENV_NAMESPACE, "car3")
    assert keyspace_of(parsed(add_runtime_arguments, [])) == KeySpace("car3")
    assert keyspace_from_args(parsed(add_namespace_argument, [])) == KeySpace("car3")
    assert keyspace_of(parsed(add_runtime_arguments, ["--namespace", "fleet/car4"])).slam_keyframe == \
        "fleet/car4/slam/keyframe"


def test_a_bad_namespace_is_refused_by_the_parser(monkeypatch, capsys):
    monkeypatch.delenv(ENV_NAMESPACE, raising=False)
    for add in (add_runtime_arguments, add_namespace_argument):
        with pytest.raises(SystemExit):
            parsed(add, ["--namespace", "car 1"])
        assert "not a valid key prefix" in capsys.readouterr().err


def test_the_router_serves_every_namespace_it_is_given():
    assert namespaces("car1, car2") == [KeySpace("car1"), KeySpace("car2")]
    with pytest.raises(argparse.ArgumentTypeError, match="'a\\*' is not a valid key prefix"):
        namespaces("car1,a*")
