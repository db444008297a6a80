"""Setuptools description of the ssarm_force_estimator ament_python package."""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'ssarm_force_estimator'

# Console scripts: an entry is listed only once the executable behind it works.
CONSOLE_SCRIPTS = [
    'ssarm_model = ssarm_force_estimator.tools.model_report:main',
    'ssarm_sim = ssarm_sim.node:main',
    'ssarm_estimator = ssarm_force_estimator.estimator_node:main',
    'ssarm_impedance = ssarm_impedance.node:main',
    'ssarm_bringup = ssarm_graph.bringup:main',
    'ssarm_record = ssarm_force_estimator.tools.record:main',
    'ssarm_replay = ssarm_force_estimator.tools.replay:main',
    'ssarm_evaluate = ssarm_force_estimator.tools.evaluate:main',
    'ssarm_calibrate = ssarm_force_estimator.tools.calibrate:main',
]

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[
        'ssarm_force_estimator', 'ssarm_force_estimator.*',
        'ssarm_sim', 'ssarm_sim.*',
        'ssarm_impedance', 'ssarm_impedance.*',
        'ssarm_graph', 'ssarm_graph.*',
    ]),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(f for f in glob('config/*') if os.path.isfile(f))),
        ('share/' + PACKAGE + '/config/scenarios', sorted(glob('config/scenarios/*.yaml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ssarm developers',
    maintainer_email='dev@ssarm.invalid',
    description='External force estimation from joint torque sensors (TDE + SISE) for ROS 2.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={'console_scripts': CONSOLE_SCRIPTS},
)
