"""Where the tests find the committed BEHAVE sample (tests/fixtures/behave_sample): a short
four-camera recording written by a renderer independent of the project's own, with its object
folder and ground truth (its README.md says what is in it)."""
from pathlib import Path

BEHAVE_SAMPLE = Path(__file__).resolve().parent / "fixtures" / "behave_sample"
BEHAVE_SEQ = BEHAVE_SAMPLE / "sequences" / "Date05_Sub02_samplechair_hand"
SAMPLE_CHAIR = BEHAVE_SAMPLE / "object" / "samplechair"
