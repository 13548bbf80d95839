import pytest

from stbtools.errors import MissingDependencyError
from stbtools.optional import require


def test_missing_optional_package_names_its_extra():
    with pytest.raises(MissingDependencyError, match=r"pip install 'stbtools\[realsense\]'"):
        require("no_such_module_for_stbtools", "realsense")
    assert require("json", "none").dumps([1]) == "[1]"
