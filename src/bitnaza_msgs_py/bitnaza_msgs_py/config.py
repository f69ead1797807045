"""
Where the suite's config files are: the installed share/ copy, else the workspace's.

The one lookup of config files (parameter YAMLs, the force-sensor DBC, the course folder).
"""
import os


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
