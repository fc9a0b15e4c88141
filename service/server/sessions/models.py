"""The JSON shapes of the session routes (pydantic models) and the ``Session`` -> ``SessionOut`` mapping."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field, field_validator

from service.store import Session

__all__ = ["Consent", "InviteCreate", "InviteOut", "SessionCreate", "SessionOut", "SessionPage",
           "session_out", "storable_text"]


def storable_text(value: str) -> str:
    """Text must be storable: refuse lone surrogates and control characters other than newlines."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("expected valid Unicode text (no lone surrogates)") from None
    if any(ord(c) < 32 and c not in "\n\t" for c in value):
        raise ValueError("expected text without control characters")
    return value


class Consent(BaseModel):
    given: bool = Field(description="the subject (or guardian) agreed to this recording")
    by: str = Field("", max_length=200, description="who recorded the consent")
    text: str = Field("", max_length=2000, description="what was agreed to, or a form reference")

    _text = field_validator("by", "text")(storable_text)


class SessionCreate(BaseModel):
    subject: str = Field(min_length=1, max_length=64, description="a pseudonym, never a name")
    exercise: str = Field("", max_length=100, description="protocol / exercise label, e.g. squats")
    notes: str = Field("", max_length=2000)
    consent: Consent
    stream: str = Field("live", description="the live stream to record")

    _text = field_validator("subject", "exercise", "notes", "stream")(storable_text)


class SessionOut(BaseModel):
    id: str
    subject: str
    exercise: str
    notes: str
    state: str
    created_at: float
    started_at: float | None
    ended_at: float | None
    end_reason: str
    n_frames: int
    duration_s: float
    channels: list[str]
    consent: dict[str, Any]
    provenance: dict[str, Any]
    key_figures: dict[str, Any] | None = Field(
        default=None, description="in listings: ROM per clinical channel, repetitions, cadence (summary)")


class InviteCreate(BaseModel):
    ttl_s: float = Field(3600.0, gt=0, le=7 * 24 * 3600, description="valid for this long (s)")
    scopes: list[str] = Field(default_factory=lambda: ["ingest", "stream", "finish"],
                              description="ingest: send camera or landmarks; stream: watch own angles; "
                                          "finish: end the session from the patient's page (needs ingest)")


class InviteOut(BaseModel):
    invite_id: str
    session_id: str
    token: str = Field(description="shown once; the patient's link carries it in its fragment")
    scopes: list[str]
    expires_at: float
    link: str = Field("", description="the patient's page: <public URL>/live#session=<id>&invite=<token>; "
                                      "the token is in the fragment, which a browser never sends")
    link_warning: str | None = Field(None, description="why a patient's device may not reach `link` "
                                                       "(a loopback address), else null")


class SessionPage(BaseModel):
    items: list[SessionOut]
    total: int
    limit: int
    offset: int


def session_out(s: Session) -> SessionOut:
    """A stored session as the routes answer it (without ``key_figures``)."""
    return SessionOut(id=s.id, subject=s.subject, exercise=s.exercise, notes=s.notes, state=s.state.value,
                      created_at=s.created_at, started_at=s.started_at, ended_at=s.ended_at,
                      end_reason=s.end_reason, n_frames=s.n_frames, duration_s=s.duration_s,
                      channels=list(s.channels), consent=dict(s.consent), provenance=dict(s.provenance))
