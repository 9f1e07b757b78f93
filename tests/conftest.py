import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))  # test helpers such as elastica_reference
