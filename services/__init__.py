"""bunny-teleop services. Each sub-package is one independently deployable service."""
