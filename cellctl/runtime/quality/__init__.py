"""The part's quality record: one JSON record and one printable HTML report per job, built from the
journal alone (record.py, pure), written at the end of every job and by `cellctl report`."""
