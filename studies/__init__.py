"""The paper's studies (make paper): not part of the iol-gen package; run from the repository."""
