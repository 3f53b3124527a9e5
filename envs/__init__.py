"""Closed-loop driving on highway-env."""
