from tests.sitl.conftest import mock_factory  # noqa: F401 - the sitl tests' fixture
