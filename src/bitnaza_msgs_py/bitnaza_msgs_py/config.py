"""
Where the suite's config files are: the installed share/ copy, else the workspace's.

The one lookup of config files (parameter YAMLs, the force-sensor DBC, the course folder).
"""
import os
from typing import List, Sequence


def config_file(package: str, name: str) -> str:
    """
    Return the path of config file ``name`` of ``package``.

    The installed ``share/<package>/config/<name>`` (found with ament_index) when it exists,
    else the workspace's ``config/<name>`` (running from the source tree).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory(package), 'config', name)
        if os.path.exists(path):
            return path
    except (ImportError, LookupError, ValueError, OSError):  # OSError: no AMENT_PREFIX_PATH
        pass
    here = os.path.dirname(os.path.abspath(__file__))
    return os.path.normpath(os.path.join(here, '..', '..', '..', 'config', name))


def node_cli_args(package: str, name: str, params_files: Sequence[str] = ()) -> List[str]:
    """
    Return the ``cli_args`` of a node that reads config file ``name`` of ``package``.

    ``params_files`` are loaded after it, later ones winning (a file's sections apply to
    the nodes they name); parameter overrides given to the node still win over every file.
    """
    args = ['--ros-args', '--params-file', config_file(package, name)]
    for path in params_files:
        args += ['--params-file', path]
    return args
