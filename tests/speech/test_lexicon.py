import pytest

from rtctl.protocol.language import CommandLanguage
from speech.lexicon import pronunciations


@pytest.mark.parametrize("alphabet", ["nato", "letters"])
def test_every_word_of_the_language_has_a_pronunciation(alphabet):
    words = CommandLanguage(spoken_alphabet=alphabet).vocabulary()
    assert set(pronunciations(words)) == set(words)


def test_letter_a_is_the_letter_name_not_the_article():
    assert pronunciations(["a"])["a"] == ["EY"]
    assert "JH UW L IY EH T" in pronunciations(["juliett"])["juliett"]


def test_unknown_word_is_named():
    with pytest.raises(KeyError, match="qwzxv"):
        pronunciations(["alpha", "qwzxv"])
