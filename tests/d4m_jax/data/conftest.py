"""Fixtures of the data tests: ``layouts``, the writers of LIBERO / LeRobot source files."""

import importlib.util
import pathlib

import pytest


def load_layouts():
  """``data_layouts.py`` as a module (tests use --import-mode=importlib: no sys.path entry)."""
  path = pathlib.Path(__file__).with_name("data_layouts.py")
  spec = importlib.util.spec_from_file_location("d4m_test_data_layouts", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


@pytest.fixture(scope="session")
def layouts():
  return load_layouts()
