# The paper's protocol: full datasets, the case's epochs and patience (nothing to override).
{}
