-- 0003: a session may wait for its patient's connection to resume (state 'waiting', until
-- resume_until), and a recording session carries the lease of the process recording it
-- (lease_until, renewed with each committed batch), so that a store shared by several
-- replicas can tell a live recording from an abandoned one. States: service/store/base.py.
--
-- SQLite cannot alter a CHECK constraint in place, and rebuilding the table would cascade-delete
-- every frame batch (foreign_keys is on and cannot be turned off inside the migration's
-- transaction). The CHECK only widens, which leaves every stored row valid and the file format
-- unchanged, so the table's definition is edited in sqlite_master, the documented procedure
-- for constraint changes ("Making Other Kinds Of Table Schema Changes", sqlite.org/lang_altertable),
-- then the columns are added, which bumps the schema cookie, so every connection re-reads it.

PRAGMA writable_schema = ON;

UPDATE sqlite_master
   SET sql = replace(sql, 'CHECK (state IN (''created'', ''recording'', ''stopped'', ''interrupted''))',
                          'CHECK (state IN (''created'', ''recording'', ''waiting'', ''stopped'', ''interrupted''))')
 WHERE type = 'table' AND name = 'sessions';

PRAGMA writable_schema = OFF;

-- after the edit: adding the columns bumps the schema cookie and re-reads the definition
ALTER TABLE sessions ADD COLUMN resume_until REAL;             -- waiting: the grace's deadline (Unix s)

ALTER TABLE sessions ADD COLUMN lease_until REAL;              -- recording: the recorder's lease (Unix s)
