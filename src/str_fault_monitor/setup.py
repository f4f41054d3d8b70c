from glob import glob

from setuptools import find_packages, setup

package_name = 'str_fault_monitor'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    extras_require={'test': ['pytest']},  # colcon test: pytest, see setup.cfg
    zip_safe=True,
    maintainer='STR fault monitor team',
    maintainer_email='str-team@example.com',
    description=('Fault monitor: norm error, threshold profiles, fault events on str/fault, '
                 'calibration, offline evaluation, report figures and bring-up of the whole '
                 'graph.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'monitor = str_fault_monitor.nodes.monitor_node:main',
            'calibrate = str_fault_monitor.cli.calibrate:main',
            'evaluate = str_fault_monitor.cli.evaluate:main',
            'report = str_fault_monitor.cli.report:main',
            'bringup = str_fault_monitor.nodes.bringup:main',
            'console = str_fault_monitor.nodes.console:main',
            'live_view = str_fault_monitor.nodes.live_view:main',
            'isolate = str_fault_monitor.cli.isolate:main',
            'isolator = str_fault_monitor.nodes.isolator_node:main',
            'fleet = str_fault_monitor.nodes.fleet:main',
            'fault_manager = str_fault_monitor.nodes.fault_manager:main',
            'faults = str_fault_monitor.cli.faults:main',
        ],
    },
)
