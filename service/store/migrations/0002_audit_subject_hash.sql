-- 0002: audit rows name a subject only by a keyed hash of the pseudonym, never the pseudonym
-- (service/store/subject_key.py; the key is a file outside the database). Rows written before
-- are rewritten once, here: the append-only trigger is dropped and recreated in this same
-- transaction, so no other writer ever sees the log mutable. subject_ref() is a function the
-- store registers on its connections (HMAC-SHA256 with the data directory's key).

DROP TRIGGER audit_log_no_update;

UPDATE audit_log SET subject = subject_ref(subject) WHERE subject IS NOT NULL;

CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log
BEGIN
    SELECT RAISE(ABORT, 'audit_log is append-only');
END;
