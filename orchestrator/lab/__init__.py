"""A secured lab: principals, the ACL, a development PKI, the Zenoh config files.

- principal.py: who is who (``Principal``) and a fleet's security settings (``Lab``);
- acl.py: the router's ACL, generated from the fleet file;
- pki.py: a development CA and the certificates it issues;
- files.py: where each lab file lives, and the Zenoh configs in them;
- lifecycle.py: ``init_lab`` (``nxtfleet lab init``), ``check_lab``, ``require_lab``;
- export.py: ``export_user`` (``nxtfleet lab export``), one person's files to hand over.
"""

from .export import export_user
from .files import LabFiles, config_for, loose_secrets, read_config, read_passwords, secret_files
from .lifecycle import LabError, check_lab, init_lab, require_lab
from .principal import ORCHESTRATOR, ROUTER, Kind, Lab, Principal

__all__ = ["ORCHESTRATOR", "ROUTER", "Kind", "Lab", "LabError", "LabFiles", "Principal",
           "check_lab", "config_for", "export_user", "init_lab", "loose_secrets", "read_config",
           "read_passwords", "require_lab", "secret_files"]
