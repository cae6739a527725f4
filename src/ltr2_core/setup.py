"""Build description of the ltr2_core Python package.

Works both under catkin_make (catkin_python_setup) and with ``pip install -e src/ltr2_core``.
The package metadata comes from package.xml in both cases.
"""

import os
import xml.etree.ElementTree as ET

from setuptools import find_packages, setup

HERE = os.path.dirname(os.path.abspath(__file__))

kwargs = dict(
    packages=find_packages(where=os.path.join(HERE, "src")),
    package_dir={"": "src"},
)

try:
    from catkin_pkg.python_setup import generate_distutils_setup
except ImportError:  # plain pip without Debian's catkin_pkg
    generate_distutils_setup = None

if generate_distutils_setup is not None:
    setup_args = generate_distutils_setup(package_xml_path=HERE, **kwargs)
else:
    _root = ET.parse(os.path.join(HERE, "package.xml")).getroot()
    setup_args = dict(
        name=_root.findtext("name"),
        version=_root.findtext("version"),
        description=" ".join(_root.findtext("description").split()),
        license=_root.findtext("license"),
        **kwargs,
    )

setup(**setup_args)
