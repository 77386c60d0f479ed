"""Reading answers: the first complete JSON object, ids as the image shows them."""

from __future__ import annotations

import pytest

from lmmcodrive.lmm.parse import MAX_ANSWER, AnswerError, extract_json, parse_id


@pytest.mark.parametrize(
    "text",
    [
        '{"a": 1}',
        'Sure! Here is the plan:\n```json\n{"a": 1}\n```\nHope this helps.',
        'I think {not json} but then {"a": 1} and {"a": 2}',
        '  \n{"a": 1}  trailing',
    ],
)
def test_extract_json_takes_the_first_complete_object(text):
    assert extract_json(text) == {"a": 1}


def test_extract_json_skips_a_broken_object_for_a_later_one():
    assert extract_json('{"a": [1, 2} oops {"b": {"c": 3}}') == {"b": {"c": 3}}


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (None, "no_content"),
        ("   ", "no_content"),
        ("no json here", "no_json"),
        ('{"a": 1', "no_json"),
        ("[1, 2]", "no_json"),
    ],
)
def test_extract_json_failures_say_why(text, reason):
    with pytest.raises(AnswerError) as err:
        extract_json(text)
    assert err.value.reason == reason


def test_extract_json_reads_a_bounded_prefix_and_evaluates_nothing():
    huge = "x" * MAX_ANSWER + '{"a": 1}'
    with pytest.raises(AnswerError):
        extract_json(huge)
    assert extract_json("{\"a\": \"__import__('os').system('false')\"}") == {"a": "__import__('os').system('false')"}


@pytest.mark.parametrize(
    ("value", "expected"), [("V3", 3), ("v3", 3), (" V 12 ", 12), ("V-4", 4), ("7", 7), (7, 7), (7.0, 7)]
)
def test_parse_id_accepts_labels_and_integers(value, expected):
    assert parse_id(value, "V") == expected


@pytest.mark.parametrize("value", ["R3", "car 3", "V3a", "", None, True, 2.5, [3]])
def test_parse_id_rejects_anything_else(value):
    with pytest.raises(AnswerError) as err:
        parse_id(value, "V")
    assert err.value.reason == "invalid"
