from glob import glob

from setuptools import Extension, find_packages, setup

package_name = 'str_dl_estimator'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    # the box loops of the learning and of Eq. 6 in C (str_dl_estimator/native.py); required:
    # the package has no other implementation of them
    ext_modules=[Extension(package_name + '._dlcore', [package_name + '/_dlcore.c'],
                           extra_compile_args=['-O3', '-std=gnu99', '-ffp-contract=fast',
                                               '-pthread', '-Wno-psabi'],
                           extra_link_args=['-pthread'])],
    install_requires=['setuptools'],
    extras_require={'test': ['pytest']},  # colcon test: pytest, see setup.cfg
    zip_safe=False,
    maintainer='STR fault monitor team',
    maintainer_email='str-team@example.com',
    description=('Deterministic learning (RBF lattice, Eqs. 3-5) of the trunk dynamics, '
                 'the train command and the real-time estimator node (Eq. 6).'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'train = str_dl_estimator.train_cli:main',
            'estimator = str_dl_estimator.estimator_node:main',
        ],
    },
)
