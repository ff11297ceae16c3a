"""The viewers: the paper's figures (`figures`), Rerun recordings (`recording`) and animations."""
