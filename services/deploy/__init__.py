"""`orbitemu deploy`: the lab deployment as installable files (certificates, configs, systemd units) and checks."""
