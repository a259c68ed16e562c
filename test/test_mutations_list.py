"""The mutation list of tools/mutate.py applies cleanly to the current core (each pattern is
found exactly once), so that ``make mutate`` cannot rot silently when the core changes."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _mutate():
    spec = importlib.util.spec_from_file_location('pbc_mutate', ROOT / 'tools' / 'mutate.py')
    mod = sys.modules.get('pbc_mutate')
    if mod is None:
        mod = importlib.util.module_from_spec(spec)
        sys.modules['pbc_mutate'] = mod      # dataclasses look their module up there
        spec.loader.exec_module(mod)
    return mod


def test_every_mutation_applies_exactly_once():
    mod = _mutate()
    names = [m.name for m in mod.MUTATIONS]
    assert len(names) == len(set(names)) and len(names) >= 10
    for m in mod.MUTATIONS:
        text = (ROOT / m.path).read_text()
        assert text.count(m.pattern) == 1, m.name
        mutated = mod.apply(text, m)
        assert mutated != text and mutated.count(m.replacement) >= 1, m.name
        compile(mutated, m.path, 'exec')      # still Python: the tests, not a crash, judge


def test_the_issue_list_is_covered():
    """The laws the mutation check must cover are all in the list."""
    names = ' '.join(m.name for m in _mutate().MUTATIONS)
    for law in ('adaptation sign', 'COM-offset', 'cos/sin', 'dissipation', 'sliding gain',
                'wheel map', 'Laplacian', 'supervisor', 'r-side', 'decoupling'):
        assert law in names, law


def test_core_tests_found():
    files = _mutate().core_tests()
    assert 'test/test_core_controllers.py' in files and 'test/test_core_bench.py' not in files
