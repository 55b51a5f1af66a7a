"""rover-vision's vision core: camera models, stereo geometry and perception on arrays.

Nothing here imports Prefect or the artifact store: this is the code that would fly.
"""

__version__ = "0.4.0"  # the release CHANGELOG.md names first; pyproject reads it here
