from glob import glob

from setuptools import find_packages, setup

package_name = 'str_driver'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    extras_require={'test': ['pytest']},  # colcon test: pytest, see setup.cfg
    zip_safe=True,
    maintainer='STR fault monitor team',
    maintainer_email='str-team@example.com',
    description=('Soft Trunk Robot driver: physical simulator with four faults, '
                 'StandardFirmata stepper backend with a motion-capture tip, recording, '
                 'replay and the dataset generator.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'driver = str_driver.driver_node:main',
            'record = str_driver.record_node:main',
            'replay = str_driver.replay_node:main',
            'simulate = str_driver.simulate_cli:main',
            'import = str_driver.importcsv:main',
        ],
    },
)
