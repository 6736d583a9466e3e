-- placerec's PostgreSQL schema, version 1 (storage.backend = "postgres").
--
-- Applied by `placerec serve` at start, in one transaction, under a session advisory lock, so that
-- nodes starting together apply it once; the version is recorded in placerec_schema, and a node
-- that finds a version newer than it knows refuses to start.
--
-- Records are the JSON the sled backend stores (src/store/records.rs), as jsonb beside the ids
-- they are looked up by; descriptors are f32 little-endian bytes, one row per frame; raw frames,
-- label maps and depth maps are stored once by sha256 and shared between scenes. Ids come from
-- one sequence, so they grow in creation order across every kind of record, as on sled.

CREATE SEQUENCE placerec_ids START WITH 1;

CREATE TABLE places (
    id BIGINT PRIMARY KEY,
    record JSONB NOT NULL
);

CREATE TABLE annotations (
    place_id BIGINT NOT NULL REFERENCES places (id) ON DELETE CASCADE,
    id BIGINT NOT NULL,
    record JSONB NOT NULL,
    PRIMARY KEY (place_id, id)
);

CREATE TABLE scenes (
    place_id BIGINT NOT NULL REFERENCES places (id) ON DELETE CASCADE,
    id BIGINT NOT NULL UNIQUE,
    record JSONB NOT NULL,
    PRIMARY KEY (place_id, id)
);

CREATE TABLE frames (
    scene_id BIGINT NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    frame INTEGER NOT NULL,
    descriptor BYTEA NOT NULL,
    PRIMARY KEY (scene_id, frame)
);

CREATE TABLE blobs (
    hash BYTEA PRIMARY KEY,
    bytes BYTEA NOT NULL
);

-- Derived data that training or a later upload writes; a place's delete removes it in the same
-- transaction (no foreign key, so that writing it never races a delete into an error).
CREATE TABLE panoramas (
    place_id BIGINT NOT NULL,
    scene_id BIGINT NOT NULL,
    views BYTEA NOT NULL,
    PRIMARY KEY (place_id, scene_id)
);

CREATE TABLE local_features (
    place_id BIGINT NOT NULL,
    scene_id BIGINT NOT NULL,
    features BYTEA NOT NULL,
    PRIMARY KEY (place_id, scene_id)
);

CREATE TABLE rerank_models (
    place_id BIGINT NOT NULL,
    mode SMALLINT NOT NULL,
    model BYTEA NOT NULL,
    PRIMARY KEY (place_id, mode)
);

CREATE TABLE models (
    place_id BIGINT PRIMARY KEY REFERENCES places (id) ON DELETE CASCADE,
    record JSONB NOT NULL
);

-- A place awaiting training, with the generation of its last upload.
CREATE TABLE dirty (
    place_id BIGINT PRIMARY KEY REFERENCES places (id) ON DELETE CASCADE,
    generation BIGINT NOT NULL
);

CREATE TABLE jobs (
    id BIGINT PRIMARY KEY,
    record JSONB NOT NULL
);

-- A finished place of a running job; failure is the error of a place that failed to train.
CREATE TABLE job_progress (
    job_id BIGINT NOT NULL,
    place_id BIGINT NOT NULL,
    failure TEXT,
    PRIMARY KEY (job_id, place_id)
);

-- API keys by the sha256 of the key (the key itself is never stored).
CREATE TABLE api_keys (
    hash BYTEA PRIMARY KEY,
    id BIGINT NOT NULL UNIQUE,
    record JSONB NOT NULL
);

CREATE TABLE meta (
    name TEXT PRIMARY KEY,
    value JSONB NOT NULL
);
