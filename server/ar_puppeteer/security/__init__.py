"""Who may talk to a follower: the local certificate authority (`pki`), the access-control table
(`acl`) and the rules for endpoints (`policy`). Plain Python: nothing here imports zenoh."""
