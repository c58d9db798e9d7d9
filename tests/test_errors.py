"""keygnet.errors: the errors keep their fields and message across a process boundary (pickle)."""

import pickle
from pathlib import Path

from keygnet.bop.download import DownloadError
from keygnet.errors import ConfigError, DataError


def test_data_error_pickles_with_its_fields():
    e = pickle.loads(pickle.dumps(DataError("run/units/a.json", "truncated JSON")))
    assert type(e) is DataError
    assert e.path == Path("run/units/a.json") and e.problem == "truncated JSON"
    assert str(e) == "run/units/a.json: truncated JSON"
    e = pickle.loads(pickle.dumps(DataError(None, "no objects")))
    assert e.path is None and str(e) == "no objects"


def test_subclasses_pickle_as_themselves():
    e = pickle.loads(pickle.dumps(DownloadError("https://example.org/x.zip", "sha256 mismatch")))
    assert type(e) is DownloadError and str(e) == "https://example.org/x.zip: sha256 mismatch"
    c = pickle.loads(pickle.dumps(ConfigError("--steps: must be >= 1, got 0")))
    assert type(c) is ConfigError and str(c) == "--steps: must be >= 1, got 0"
