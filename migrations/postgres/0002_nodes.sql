-- placerec's PostgreSQL schema, version 2: several nodes serve one database.
--
-- The map version. Every write that changes what a node answers from (a model, a meta setting
-- such as the calibration or the fusion weights, a re-rank model, a place's edit or delete) bumps
-- it in the same transaction, by the triggers below, and notifies the channel `placerec_map`
-- (delivered at commit). A node follows the map by re-reading what changed since the version it
-- loaded: on a notification, and at least once per `storage.follow_poll_ms` in case one was
-- missed. The single row is locked by each bump until its transaction commits, so versions
-- become visible in the order they were drawn and a node that read version v has seen every
-- change numbered v or lower.

CREATE TABLE map_version (
    singleton BOOLEAN PRIMARY KEY DEFAULT TRUE CHECK (singleton),
    version BIGINT NOT NULL
);
INSERT INTO map_version (version) VALUES (0);

-- The version that last wrote each model, and the node that wrote it (so that a node does not
-- read back what it wrote itself).
ALTER TABLE models
    ADD COLUMN version BIGINT NOT NULL DEFAULT 0,
    ADD COLUMN written_by TEXT;
CREATE INDEX models_by_version ON models (version);

CREATE FUNCTION placerec_bump_map_version() RETURNS BIGINT LANGUAGE plpgsql AS $$
DECLARE
    bumped BIGINT;
BEGIN
    UPDATE map_version SET version = version + 1 RETURNING version INTO bumped;
    -- One notification per transaction: PostgreSQL folds equal payloads of one transaction.
    PERFORM pg_notify('placerec_map', '');
    RETURN bumped;
END
$$;

CREATE FUNCTION placerec_model_versioned() RETURNS TRIGGER LANGUAGE plpgsql AS $$
BEGIN
    NEW.version := placerec_bump_map_version();
    RETURN NEW;
END
$$;

CREATE FUNCTION placerec_map_changed() RETURNS TRIGGER LANGUAGE plpgsql AS $$
BEGIN
    PERFORM placerec_bump_map_version();
    RETURN NULL;
END
$$;

CREATE TRIGGER models_versioned BEFORE INSERT OR UPDATE ON models
    FOR EACH ROW EXECUTE FUNCTION placerec_model_versioned();
CREATE TRIGGER models_deleted AFTER DELETE ON models
    FOR EACH STATEMENT EXECUTE FUNCTION placerec_map_changed();
CREATE TRIGGER meta_changed AFTER INSERT OR UPDATE OR DELETE ON meta
    FOR EACH STATEMENT EXECUTE FUNCTION placerec_map_changed();
CREATE TRIGGER rerank_models_changed AFTER INSERT OR UPDATE OR DELETE ON rerank_models
    FOR EACH STATEMENT EXECUTE FUNCTION placerec_map_changed();
CREATE TRIGGER places_changed AFTER UPDATE OR DELETE ON places
    FOR EACH STATEMENT EXECUTE FUNCTION placerec_map_changed();

-- Shared training: a node claims a queued job (or a running one whose lease ran out) with
-- FOR UPDATE SKIP LOCKED and holds it under a lease that its heartbeat extends; a node that dies
-- stops extending it, and another node resumes the job from its recorded progress.
ALTER TABLE jobs
    ADD COLUMN lease_owner TEXT,
    ADD COLUMN lease_until TIMESTAMPTZ;
CREATE INDEX jobs_active ON jobs (id) WHERE record->>'state' IN ('queued', 'running');
