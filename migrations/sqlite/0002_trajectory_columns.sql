-- The column map of a trajectory text export (the upload's `columns`, as
-- formats::trajtext::TrajTextOptions writes it), kept with the file for the jobs, and with a
-- resumable upload until its last chunk. NULL: none given.
ALTER TABLE files ADD COLUMN trajectory_columns TEXT;
ALTER TABLE uploads ADD COLUMN trajectory_columns TEXT;
