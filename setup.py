"""Build of the optional compiled estimator kernel; everything else is in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "services.estimator._kalman",
            ["services/estimator/_kalman.c"],
            optional=True,  # no compiler: the install goes on and the filters use their numpy path
            extra_compile_args=["-O2"],
        )
    ]
)
