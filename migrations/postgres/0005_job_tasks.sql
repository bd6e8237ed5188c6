-- A georeference job split into one task per line, which any worker may claim: each task has
-- its own lease and fence, as a job has, so that a worker killed on a line loses that line's
-- attempt alone. inputs_key names what the task was made from (the job's inputs and params):
-- a retried job keeps the tasks that succeeded on the same inputs and makes the rest again.
CREATE TABLE job_tasks (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    line BIGINT NOT NULL,
    name TEXT NOT NULL,
    inputs_key TEXT NOT NULL,
    state TEXT NOT NULL,
    progress DOUBLE PRECISION NOT NULL DEFAULT 0,
    attempts BIGINT NOT NULL DEFAULT 0,
    max_attempts BIGINT NOT NULL,
    run_after BIGINT NOT NULL,
    lease_owner TEXT,
    lease_expires_at BIGINT,
    fence BIGINT NOT NULL DEFAULT 0,
    worker TEXT,
    error TEXT,
    result TEXT,
    artifacts TEXT,
    started_at BIGINT,
    finished_at BIGINT,
    updated_at BIGINT NOT NULL,
    PRIMARY KEY (job_id, line)
);
CREATE INDEX job_tasks_claimable ON job_tasks (state, run_after);
CREATE TABLE task_attempts (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    line BIGINT NOT NULL,
    fence BIGINT NOT NULL,
    attempt BIGINT NOT NULL,
    worker TEXT NOT NULL,
    started_at BIGINT NOT NULL,
    finished_at BIGINT,
    outcome TEXT,
    error TEXT,
    PRIMARY KEY (job_id, line, fence)
);
