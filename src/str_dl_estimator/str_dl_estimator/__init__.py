# The compiled _dlcore lives in the installed package.  A source checkout imported before
# the install (``python -m pytest`` run in src/str_dl_estimator, as ``colcon test`` does)
# finds it there: every str_dl_estimator directory on sys.path is part of the package path.
from pkgutil import extend_path

__path__ = extend_path(__path__, __name__)
