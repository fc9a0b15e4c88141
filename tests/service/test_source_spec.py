"""One source classifier: the worker, the server's clock and the command line agree on every spec."""

from __future__ import annotations

import pytest

from service.capture.sources import CameraSource, FileSource, StreamSource, open_source
from service.source_spec import is_live, source_kind

KINDS = [
    ("demo", "demo"), ("replay:/data/squat.npz", "replay"), ("push", "push"), ("0", "camera"),
    (" 2 ", "camera"), ("/dev/video1", "camera"), ("/dev/v4l/by-id/usb-cam", "camera"),
    ("rtsp://cam/live", "stream"), ("HTTPS://cam/x", "stream"), ("file:///data/walk.mp4", "file"),
    ("walk.mp4", "file"), ("/no/such/file.mp4", "file"), ("/dev/videos/walk.mp4", "file"),
]


@pytest.mark.parametrize(("spec", "kind"), KINDS)
def test_each_spec_has_one_kind_and_clock(spec: str, kind: str) -> None:
    assert source_kind(spec) == kind
    assert is_live(spec) == (kind in ("camera", "stream", "push"))


def test_a_file_url_runs_on_media_time_like_its_path() -> None:
    # was: the server gave file:// the live clock, the command line a loop only for existing files
    assert not is_live("file:///data/walk.mp4") and not is_live("/data/missing.mp4")


@pytest.mark.parametrize(("spec", "cls"), [("1", CameraSource), ("rtsp://cam/live", StreamSource),
                                          ("file:///data/walk.mp4", FileSource), ("walk.mp4", FileSource)])
def test_open_source_builds_what_the_classifier_says(spec: str, cls: type) -> None:
    with open_source(spec) as source:
        assert isinstance(source, cls)


@pytest.mark.parametrize("spec", ["", "  ", "ftp://host/walk.mp4"])
def test_specs_that_cannot_be_meant_are_refused(spec: str) -> None:
    with pytest.raises(ValueError, match=r"empty|unsupported URL scheme 'ftp'"):
        source_kind(spec)


@pytest.mark.parametrize("spec", ["demo", "push", "replay:x.npz"])
def test_open_source_leaves_the_workers_own_sources_to_it(spec: str) -> None:
    with pytest.raises(ValueError, match="the worker builds itself"):
        open_source(spec)
