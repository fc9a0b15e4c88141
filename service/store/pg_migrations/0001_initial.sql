-- 0001 (PostgreSQL): the schema of SQLite's migrations 0001-0003 in one step: sessions with
-- their waiting/lease times, frame batches, summaries, API keys, invites, the append-only audit
-- log (subjects only as keyed hashes), and a check value of the audit log's subject key.
-- Times: *_at are Unix seconds (UTC, double precision); t0/t1 are capture seconds of the stream.
-- JSON columns hold the store's compact JSON text (service/store/codec.py), as on SQLite.

CREATE TABLE sessions (
    id           text PRIMARY KEY,                   -- 32 hex digits, random
    subject      text NOT NULL,                      -- pseudonym, never a name
    exercise     text NOT NULL DEFAULT '',
    notes        text NOT NULL DEFAULT '',
    consent      text NOT NULL,                      -- JSON object: the consent record
    provenance   text NOT NULL,                      -- JSON object: table, estimator, software...
    state        text NOT NULL DEFAULT 'created'
                 CHECK (state IN ('created', 'recording', 'waiting', 'stopped', 'interrupted')),
    created_at   double precision NOT NULL,
    started_at   double precision,
    ended_at     double precision,
    end_reason   text NOT NULL DEFAULT '',
    stream       text,                               -- JSON StreamInfo, set on start
    channels     text,                               -- JSON list of the K angle channel names
    n_channels   integer NOT NULL DEFAULT 0,
    n_segments   integer NOT NULL DEFAULT 0,
    n_keypoints  integer NOT NULL DEFAULT 0,
    n_batches    integer NOT NULL DEFAULT 0,
    n_frames     bigint NOT NULL DEFAULT 0,
    t_first      double precision,
    t_last       double precision,
    resume_until double precision,                   -- waiting: the grace's deadline
    lease_until  double precision,                   -- recording: the recorder's lease
    made_seq     bigint GENERATED ALWAYS AS IDENTITY -- creation order (ties of created_at)
);
CREATE INDEX sessions_by_created ON sessions (created_at);
CREATE INDEX sessions_by_subject ON sessions (subject, created_at);
CREATE INDEX sessions_by_exercise ON sessions (exercise, created_at);
CREATE INDEX sessions_by_state ON sessions (state);

-- One row per committed batch. Arrays are C-order little-endian bytes (bytea) with fixed
-- dtypes: t float64 [n]; valid uint8 [n]; raw, filtered float32 [n, n_channels]; rotations
-- float32 [n, n_segments, 3, 3]; root float32 [n, 3] or NULL; keypoints float32
-- [n, n_keypoints, 3] or NULL. reasons: JSON list of n strings, NULL when all are empty.
CREATE TABLE frame_batches (
    session_id   text NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    seq          integer NOT NULL CHECK (seq >= 0),
    n            integer NOT NULL CHECK (n > 0),
    n_channels   integer NOT NULL CHECK (n_channels >= 0),
    n_segments   integer NOT NULL CHECK (n_segments > 0),
    n_keypoints  integer NOT NULL DEFAULT 0 CHECK (n_keypoints >= 0),
    t0           double precision NOT NULL,
    t1           double precision NOT NULL CHECK (t1 >= t0),
    t            bytea NOT NULL CHECK (octet_length(t) = 8 * n),
    valid        bytea NOT NULL CHECK (octet_length(valid) = n),
    reasons      text,
    raw          bytea NOT NULL CHECK (octet_length(raw) = 4 * n * n_channels),
    filtered     bytea NOT NULL CHECK (octet_length(filtered) = 4 * n * n_channels),
    rotations    bytea NOT NULL CHECK (octet_length(rotations) = 36 * n * n_segments),
    root         bytea CHECK (root IS NULL OR octet_length(root) = 12 * n),
    keypoints    bytea CHECK (keypoints IS NULL OR octet_length(keypoints) = 12 * n * n_keypoints),
    written_at   double precision NOT NULL,
    PRIMARY KEY (session_id, seq)
);

CREATE TABLE summaries (
    session_id  text PRIMARY KEY REFERENCES sessions (id) ON DELETE CASCADE,
    version     text NOT NULL,
    data        text NOT NULL,                       -- JSON object
    updated_at  double precision NOT NULL
);

-- Secrets are stored as salted scrypt hashes; kdf names the parameters ("scrypt:n:r:p").
CREATE TABLE api_keys (
    id          text PRIMARY KEY,                    -- public prefix of the key
    name        text NOT NULL,
    role        text NOT NULL CHECK (role IN ('device', 'clinician', 'admin')),
    kdf         text NOT NULL,
    salt        bytea NOT NULL,
    hash        bytea NOT NULL,
    created_at  double precision NOT NULL,
    revoked_at  double precision
);

CREATE TABLE invites (
    id           text PRIMARY KEY,
    session_id   text NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    scopes       text NOT NULL,                      -- JSON list, e.g. ["ingest", "stream"]
    kdf          text NOT NULL,
    salt         bytea NOT NULL,
    hash         bytea NOT NULL,
    created_at   double precision NOT NULL,
    expires_at   double precision NOT NULL,
    consumed_at  double precision,
    revoked_at   double precision
);
CREATE INDEX invites_by_session ON invites (session_id);

-- Append-only: no foreign keys (deleting or erasing a session keeps its entries), and triggers
-- refuse UPDATE, DELETE and TRUNCATE for every role, the table's owner included.
CREATE TABLE audit_log (
    id          bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    at          double precision NOT NULL,
    actor       text NOT NULL,
    action      text NOT NULL,
    session_id  text,
    subject     text,                                -- keyed hash of the pseudonym (32 hex)
    detail      text NOT NULL DEFAULT '{}'           -- JSON object
);
CREATE INDEX audit_by_session ON audit_log (session_id);
CREATE INDEX audit_by_subject ON audit_log (subject);

CREATE FUNCTION audit_log_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'audit_log is append-only' USING ERRCODE = 'insufficient_privilege';
END
$$;

CREATE TRIGGER audit_log_no_update BEFORE UPDATE OR DELETE ON audit_log
    FOR EACH ROW EXECUTE FUNCTION audit_log_append_only();

CREATE TRIGGER audit_log_no_truncate BEFORE TRUNCATE ON audit_log
    FOR EACH STATEMENT EXECUTE FUNCTION audit_log_append_only();

-- The audit log's subject key stays outside the database (a file in each replica's data
-- directory); this keyed hash of a fixed text lets every replica check it holds the same key.
CREATE TABLE store_meta (
    name   text PRIMARY KEY,
    value  text NOT NULL
);
