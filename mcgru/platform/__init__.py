"""What every part of mcgru uses about the process and the machine: where its files live
(`home`), writes that survive a power loss or stay private (`files`), the config files it ships
(`resources`), locks between processes (`locking`), the cores this process may use (`cores`),
credentials kept out of every output (`masking`) and its dependencies kept quiet on the terminal
(`terminal`). Nothing here imports the rest of mcgru."""
